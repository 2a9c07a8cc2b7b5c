"""Which UAV pairs interact (paper Eq. 6 within the interaction range).

Small clusters use the dense N^2 distance matrix; large ones a k-d tree (scipy's cKDTree), which finds
the pairs within range in about O(N log N) instead of O(N^2).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

DENSE_MAX_N = 256  # below this the dense matrix is faster than building a tree


def pairs_within(pos_m: np.ndarray, range_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays (i, j), i < j, of all pairs of rows of ``pos_m`` (N,3) closer than ``range_m``."""
    n = len(pos_m)
    if n < 2:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty
    if n <= DENSE_MAX_N:
        diff = pos_m[:, None, :] - pos_m[None, :, :]
        close = np.einsum("ijk,ijk->ij", diff, diff) < range_m * range_m
        i, j = np.nonzero(np.triu(close, k=1))
        return i, j
    pairs = cKDTree(pos_m).query_pairs(range_m, output_type="ndarray")
    # query_pairs keeps distances <= range; apply the dense path's strict test so both agree exactly.
    diff = pos_m[pairs[:, 0]] - pos_m[pairs[:, 1]]
    pairs = pairs[np.einsum("ij,ij->i", diff, diff) < range_m * range_m]
    return pairs[:, 0], pairs[:, 1]


def cross_pairs_within(pos_a_m: np.ndarray, pos_b_m: np.ndarray, range_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays (a, b) of pairs between two sets (N,3), (K,3) closer than ``range_m`` (dense)."""
    diff = pos_a_m[:, None, :] - pos_b_m[None, :, :]
    a, b = np.nonzero(np.einsum("ijk,ijk->ij", diff, diff) < range_m * range_m)
    return a, b
