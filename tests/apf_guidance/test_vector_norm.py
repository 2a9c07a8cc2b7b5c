"""vector_norm.norm is np.linalg.norm over the last axis, bit for bit (the layer's outputs must not move)."""

import numpy as np
import pytest

from apf_guidance.vector_norm import norm


@pytest.mark.parametrize("shape", [(0, 3), (1, 3), (100, 3), (2000, 3), (100, 5, 3), (13, 2, 2), (7, 1), (4, 6, 7)])
def test_norm_is_numpys_bit_for_bit(shape):
    rng = np.random.default_rng(len(shape) * 100 + shape[-1])
    v = rng.normal(size=shape) * rng.uniform(1e-3, 1e3, size=shape[:-1] + (1,))
    np.testing.assert_array_equal(norm(v), np.linalg.norm(v, axis=-1))


def test_norm_of_special_values():
    v = np.array([[0.0, 0.0, 0.0], [np.nan, 1.0, 0.0], [np.inf, 1.0, 0.0], [-3.0, 4.0, 0.0], [1e200, 1e200, 0.0]])
    with np.errstate(over="ignore"):        # the 1e200 row overflows in both
        got, want = norm(v), np.linalg.norm(v, axis=-1)
    assert got[0] == 0.0 and np.isnan(got[1]) and got[2] == np.inf and got[3] == 5.0
    assert got[4] == np.inf     # overflow, as a plain sum of squares (np.linalg.norm does not rescale either)
    np.testing.assert_array_equal(got, want)
