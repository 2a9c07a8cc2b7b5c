"""Neighbour search (apf_guidance.neighbours): the dense and k-d tree paths find the same pairs."""

from __future__ import annotations

import numpy as np
import pytest

from apf_guidance import neighbours as nb


def _brute(pos: np.ndarray, r: float) -> set[tuple[int, int]]:
    d2 = np.sum((pos[:, None] - pos[None]) ** 2, axis=2)
    return {(i, j) for i in range(len(pos)) for j in range(i + 1, len(pos)) if d2[i, j] < r * r}


def _as_set(i: np.ndarray, j: np.ndarray) -> set[tuple[int, int]]:
    assert len(i) == len(j)
    pairs = {(int(a), int(b)) for a, b in zip(i, j, strict=True)}
    assert len(pairs) == len(i), "no duplicates"
    assert all(a < b for a, b in pairs), "i < j"
    return pairs


def _lattice(n_side: int, spacing: float) -> np.ndarray:
    g = np.arange(n_side, dtype=float) * spacing
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)


CLOUDS = {
    "random": lambda rng: rng.uniform(0, 20, size=(300, 3)),
    "lattice_at_range": lambda rng: _lattice(7, 2.0),          # many pairs exactly at the range
    "lattice_jittered": lambda rng: _lattice(7, 2.0) + rng.normal(scale=1e-9, size=(343, 3)),
    "clustered": lambda rng: np.repeat(rng.uniform(0, 30, size=(30, 3)), 10, axis=0)
    + rng.normal(scale=0.5, size=(300, 3)),
    # Clusters kilometres apart: a bounding box far too large for a cell grid (k-d tree territory).
    "spread_clusters": lambda rng: np.repeat(rng.uniform(0, 3000, size=(30, 3)), 10, axis=0)
    + rng.normal(scale=0.7, size=(300, 3)),
    "spread_lattices": lambda rng: np.vstack([_lattice(4, 2.0) + off for off in
                                              rng.uniform(0, 5000, size=(6, 3)).round()]),
}


@pytest.mark.parametrize("cloud", list(CLOUDS))
@pytest.mark.parametrize("r", [0.5, 2.0, 3.5])
def test_tree_path_equals_dense_path(cloud, r, rng, monkeypatch):
    pos = CLOUDS[cloud](rng)
    assert len(pos) > nb.DENSE_MAX_N  # the default takes the large-cluster path
    tree = _as_set(*nb.pairs_within(pos, r))
    monkeypatch.setattr(nb, "DENSE_MAX_N", 10**9)
    dense = _as_set(*nb.pairs_within(pos, r))
    assert tree == dense == _brute(pos, r)
    if "lattice" not in cloud or r > 2.0:
        assert len(dense) > 0
    if cloud in ("lattice_at_range", "spread_lattices") and r == 2.0:
        assert not dense, "pairs exactly at the range are out of it on both paths"


def test_small_cluster_tree_forced(rng, monkeypatch):
    pos = rng.uniform(0, 5, size=(40, 3))
    dense = _as_set(*nb.pairs_within(pos, 2.0))
    monkeypatch.setattr(nb, "DENSE_MAX_N", 1)
    assert _as_set(*nb.pairs_within(pos, 2.0)) == dense == _brute(pos, 2.0)


def test_degenerate_inputs(monkeypatch):
    for n in (0, 1):
        i, j = nb.pairs_within(np.zeros((n, 3)), 2.0)
        assert len(i) == len(j) == 0
    far = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    assert len(nb.pairs_within(far, 2.0)[0]) == 0
    same = np.zeros((3, 3))
    assert _as_set(*nb.pairs_within(same, 2.0)) == {(0, 1), (0, 2), (1, 2)}
    monkeypatch.setattr(nb, "DENSE_MAX_N", 1)
    assert _as_set(*nb.pairs_within(same, 2.0)) == {(0, 1), (0, 2), (1, 2)}
    assert len(nb.pairs_within(far, 2.0)[0]) == 0


def test_cross_pairs(rng):
    a = rng.uniform(0, 6, size=(5, 3))
    b = rng.uniform(0, 6, size=(30, 3))
    ia, jb = nb.cross_pairs_within(a, b, 2.0)
    got = {(int(x), int(y)) for x, y in zip(ia, jb, strict=True)}
    d = np.linalg.norm(a[:, None] - b[None], axis=2)
    assert got == {(x, y) for x in range(5) for y in range(30) if d[x, y] < 2.0}
    assert got
    # Exactly at the range: excluded, as in pairs_within.
    ia, _ = nb.cross_pairs_within(np.zeros((1, 3)), np.array([[2.0, 0.0, 0.0], [1.999, 0.0, 0.0]]), 2.0)
    assert list(ia) == [0]
    ia, jb = nb.cross_pairs_within(np.zeros((1, 3)), np.zeros((0, 3)), 2.0)
    assert len(ia) == len(jb) == 0
