"""Which UAV pairs interact (paper Eq. 6 within the interaction range).

Small clusters use the condensed pairwise distance vector (scipy's ``pdist``, one C loop over the
N(N-1)/2 pairs); large ones a k-d tree (scipy's cKDTree), which finds the pairs within range in about
O(N log N) instead of O(N^2). Both apply the same strict test ``d^2 < range^2`` and return the pairs in
the same (row-major) order, so the summed forces do not depend on which path ran.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist

DENSE_MAX_N = 256  # below this the condensed distance vector is faster than building a tree


@lru_cache(maxsize=16)
def _upper_triangle(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(i, j) of the condensed pdist order: row-major, i < j (cached per n: the roll-out reuses it)."""
    i, j = np.triu_indices(n, k=1)
    i, j = i.astype(np.intp), j.astype(np.intp)
    i.flags.writeable = j.flags.writeable = False
    return i, j


def pairs_within(pos_m: np.ndarray, range_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays (i, j), i < j, of all pairs of rows of ``pos_m`` (N,3) closer than ``range_m``,
    sorted by i, then j."""
    n = len(pos_m)
    if n < 2:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty
    if n <= DENSE_MAX_N:
        close = np.flatnonzero(pdist(pos_m, "sqeuclidean") < range_m * range_m)
        i, j = _upper_triangle(n)
        return i[close], j[close]
    pairs = cKDTree(pos_m).query_pairs(range_m, output_type="ndarray")
    # query_pairs keeps distances <= range; apply the dense path's strict test so both agree exactly.
    diff = pos_m[pairs[:, 0]] - pos_m[pairs[:, 1]]
    pairs = pairs[np.einsum("ij,ij->i", diff, diff) < range_m * range_m]
    key = np.sort(np.minimum(pairs[:, 0], pairs[:, 1]).astype(np.int64) * n + np.maximum(pairs[:, 0], pairs[:, 1]))
    return (key // n).astype(np.intp), (key % n).astype(np.intp)


def cross_pairs_within(pos_a_m: np.ndarray, pos_b_m: np.ndarray, range_m: float,
                       ids_a: np.ndarray | None = None, ids_b: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays (a, b) of pairs between two sets (N,3), (K,3) closer than ``range_m`` (dense).

    With ``ids_a`` (N,) and ``ids_b`` (K,) given, pairs whose ids are equal are dropped: a vehicle is
    never its own neighbour (e.g. its own GLOBAL_POSITION_INT track in a shared swarm picture)."""
    diff = pos_a_m[:, None, :] - pos_b_m[None, :, :]
    close = np.einsum("ijk,ijk->ij", diff, diff) < range_m * range_m
    if ids_a is not None or ids_b is not None:
        if ids_a is None or ids_b is None or len(ids_a) != len(pos_a_m) or len(ids_b) != len(pos_b_m):
            raise ValueError("ids_a and ids_b must both be given, one id per row of their position arrays")
        close &= np.asarray(ids_a)[:, None] != np.asarray(ids_b)[None, :]
    a, b = np.nonzero(close)
    return a, b
