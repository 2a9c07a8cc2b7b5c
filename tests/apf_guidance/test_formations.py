"""Formation slot generators (apf_guidance.formations): shapes, counts, spacing, centring."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from apf_guidance import formations as fm
from apf_guidance.bounds import Positive

C = np.array([36.0, -2.0, -10.0])


def _min_spacing(slots: np.ndarray) -> float:
    d = np.linalg.norm(slots[:, None] - slots[None], axis=2)
    d[np.diag_indices(len(slots))] = np.inf
    return float(d.min())


def test_grid_3x3():
    s = fm.grid_slots(9, C, 4.0)
    assert s.shape == (9, 3)
    assert set(np.round(s[:, 0] - C[0], 9)) == {-4.0, 0.0, 4.0}
    assert set(np.round(s[:, 1] - C[1], 9)) == {-4.0, 0.0, 4.0}
    np.testing.assert_allclose(s[:, 2], C[2])
    np.testing.assert_allclose(s.mean(axis=0), C)
    assert _min_spacing(s) == pytest.approx(4.0)
    # Row-major: rows along north, columns along east.
    np.testing.assert_allclose(s[0] - C, [-4.0, -4.0, 0.0])
    np.testing.assert_allclose(s[1] - C, [-4.0, 0.0, 0.0])
    np.testing.assert_allclose(s[3] - C, [0.0, -4.0, 0.0])


def test_grid_with_columns_and_partial_row():
    s = fm.grid_slots(6, C, 2.0, columns=3)
    assert s.shape == (6, 3)
    np.testing.assert_allclose(sorted(set(np.round(s[:, 0] - C[0], 9))), [-1.0, 1.0])
    np.testing.assert_allclose(s.mean(axis=0), C)
    s = fm.grid_slots(7, C, 3.0, columns=3)  # 3 rows, the last holding one vehicle
    assert s.shape == (7, 3) and _min_spacing(s) == pytest.approx(3.0)
    assert len({tuple(r) for r in np.round(s, 9)}) == 7
    s = fm.grid_slots(100, np.zeros(3), 2.5)
    assert s.shape == (100, 3) and _min_spacing(s) == pytest.approx(2.5)
    np.testing.assert_allclose(s.mean(axis=0), 0.0, atol=1e-12)


@pytest.mark.parametrize("axis,col", [("east", 1), ("north", 0)])
def test_line(axis, col):
    s = fm.line_slots(5, C, 2.0, axis=axis)
    assert s.shape == (5, 3)
    np.testing.assert_allclose(s[:, col] - C[col], [-4.0, -2.0, 0.0, 2.0, 4.0])
    other = [k for k in range(3) if k != col]
    np.testing.assert_allclose(s[:, other], np.broadcast_to(C[other], (5, 2)))
    assert _min_spacing(s) == pytest.approx(2.0)


def test_cross_nine():
    s = fm.cross_slots(9, C, 3.5)
    assert s.shape == (9, 3)
    off = s - C
    np.testing.assert_allclose(off[0], 0.0)
    np.testing.assert_allclose(off[:, 2], 0.0)
    # Every slot on the north or east axis through the centre; two per arm at 3.5 and 7 m.
    assert np.all((np.abs(off[:, 0]) < 1e-12) | (np.abs(off[:, 1]) < 1e-12))
    np.testing.assert_allclose(sorted(np.linalg.norm(off, axis=1)), [0] + [3.5] * 4 + [7.0] * 4)
    np.testing.assert_allclose(off[1:5, :2], [[3.5, 0], [0, 3.5], [-3.5, 0], [0, -3.5]])
    np.testing.assert_allclose(s.mean(axis=0), C)
    assert _min_spacing(s) == pytest.approx(3.5)


@pytest.mark.parametrize("n", [1, 2, 5, 13])
def test_cross_counts(n):
    s = fm.cross_slots(n, C, 2.0)
    assert s.shape == (n, 3)
    assert len({tuple(r) for r in np.round(s, 9)}) == n
    if n > 1:
        assert _min_spacing(s) == pytest.approx(2.0)


@pytest.mark.parametrize("n", [3, 6, 9])
def test_circle(n):
    s = fm.circle_slots(n, C, 5.0)
    assert s.shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm((s - C)[:, :2], axis=1), 5.0)
    np.testing.assert_allclose(s[:, 2], C[2])
    np.testing.assert_allclose(s[0] - C, [5.0, 0.0, 0.0], atol=1e-12)  # first slot due north
    assert _min_spacing(s) == pytest.approx(2 * 5.0 * math.sin(math.pi / n))
    np.testing.assert_allclose(s.mean(axis=0), C, atol=1e-12)


def test_single_vehicle_everywhere_at_centre_or_circle():
    for s in (fm.grid_slots(1, C, 4.0), fm.line_slots(1, C, 4.0), fm.cross_slots(1, C, 4.0)):
        np.testing.assert_allclose(s, C[None])
    np.testing.assert_allclose(fm.circle_slots(1, C, 2.0), [C + [2.0, 0.0, 0.0]])


# ------------------------------------------------------------------------------------ the shape registry


@pytest.mark.parametrize("shape", list(fm.SHAPES))
@pytest.mark.parametrize("n", [1, 4, 9])
def test_every_registered_shape_gives_n_distinct_slots_at_the_centre_depth(shape, n):
    """The contract a new entry of formations.SHAPES must meet, with its required keys set to 3 m."""
    keys = {k.name: 3.0 for k in fm.shape_keys(shape) if k.required}
    s = fm.shape_slots(shape, n, C, keys)
    assert s.shape == (n, 3) and np.isfinite(s).all()
    assert len({tuple(r) for r in np.round(s, 9)}) == n
    np.testing.assert_allclose(s[:, 2], C[2])


def test_shape_keys_come_from_the_generator_signature():
    assert [(k.name, k.required) for k in fm.shape_keys("grid")] == [("spacing_m", True), ("columns", False)]
    assert [(k.name, k.required, k.default) for k in fm.shape_keys("line")] == [("spacing_m", True, None),
                                                                                 ("axis", False, "east")]
    assert [k.name for k in fm.shape_keys("circle")] == ["radius_m"]


def test_a_shape_is_one_registry_entry(monkeypatch):
    """Adding a shape: one generator and one formations.SHAPES entry; the schema takes the keys, their limits
    and which are required from the signature (here a vertical column with a new key ``step_m``)."""
    from apf_guidance.scenario_schema import formation_model

    def column_slots(n: int, center_ned_m: np.ndarray, step_m: Positive) -> np.ndarray:
        return center_ned_m + np.column_stack([np.zeros(n), np.zeros(n), -step_m * np.arange(n)])

    monkeypatch.setitem(fm.SHAPES, "column", column_slots)
    model = formation_model()
    f = model.model_validate({"shape": "column", "center_ned_m": [1, 2, -5], "step_m": 2})
    np.testing.assert_allclose(f.slots(3), [[1, 2, -5], [1, 2, -7], [1, 2, -9]])
    for bad, fragment in (({"shape": "column", "center_ned_m": [1, 2, -5]}, "needs 'step_m'"),
                          ({"shape": "column", "center_ned_m": [1, 2, -5], "step_m": -1}, "greater than 0"),
                          ({"shape": "column", "center_ned_m": [1, 2, -5], "step_m": 1, "spacing_m": 2},
                           "does not use ['spacing_m']"),
                          ({"shape": "grid", "center_ned_m": [1, 2, -5], "spacing_m": 1, "step_m": 2},
                           "does not use ['step_m']")):
        with pytest.raises(ValueError, match=re.escape(fragment)):
            model.model_validate(bad)
