"""Euclidean norms of the rows of small vectors, the hot path's replacement for ``np.linalg.norm(v, axis=-1)``.

``np.linalg.norm`` along a short last axis is a general reduction: 1.4-3.7x slower than three multiplies and two
adds at the layer's sizes (7 vs 5 us for 100 rows, 52 vs 14 us for 2,000; ``docs/science.md``, "Costs").
:func:`norm` sums the squares in the same order numpy does for an axis this short (``(x^2 + y^2) + z^2``),
so it is bit for bit ``np.linalg.norm(v, axis=-1)`` (tests/apf_guidance/test_vector_norm.py). Pure numpy.
"""

from __future__ import annotations

import numpy as np


def norm(v: np.ndarray) -> np.ndarray:
    """|v| over the last axis (length 1-7; the project's vectors are 2 or 3 long), shape ``v.shape[:-1]``."""
    if v.shape[-1] == 3:
        x, y, z = v[..., 0], v[..., 1], v[..., 2]
        return np.sqrt(x * x + y * y + z * z)
    s = v[..., 0] * v[..., 0]
    for k in range(1, v.shape[-1]):
        s = s + v[..., k] * v[..., k]
    return np.sqrt(s)
