"""The safety layer's solver: many small 3-D QPs (least-squares change of the nominal under barrier rows
and ``|a| <= a_max``), solved in closed form over active sets, vectorised over the vehicles.

**Solver.** In 3-D the optimum is fixed by at most three active planes, or the ``a_max`` sphere and at most
two planes. For each vehicle the ``max_constraints`` most binding rows (plus the velocity half-space
``v_hat.a <= (v_max - |v|)/T``) are kept and every active set is enumerated in closed form, vectorised over
the vehicles; the feasible candidate of least cost is the QP optimum (the problem is strictly convex;
3-plane vertices are enumerated among the 6 most binding rows only, see :func:`solve_qp`). Before that, the
closed form for one barrier (the projection onto the most binding one, or onto its circle on the ``a_max``
sphere) is tried: when it meets every other row it is the optimum, which is the common case.
If no candidate is feasible (a crowd: each barrier assumes braking that the others use up) the fallback is
the safest bounded acceleration: every barrier is relaxed by the same margin t (m/s^2 along its normal),
and the least t for which some ``|a| <= a_max`` meets them all is found by bisection (t = the largest
violation at a = 0 always works), i.e. the acceleration that brakes away from the worst barrier as hard as
the others allow (``SafetyOutput.infeasible`` flags it). Finally ``limits.limit_acceleration`` applies the exact
velocity ball. ``tools/bench_safety.py --solver-timing`` compares this with OSQP and Clarabel.
"""

from __future__ import annotations

from functools import lru_cache
from itertools import combinations

import numpy as np

from .params import ApfParams
from .safety_params import SafetyParams
from .vector_norm import norm as row_norm

_FALLBACK_BISECTIONS = 10
_TRIPLE_ROWS = 6       # 3-plane vertices among the 6 most binding rows (and the velocity row)


@lru_cache(maxsize=16)
def _active_sets(k: int, triple_rows: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Index arrays of all 1- and 2-row subsets of k rows, and of the 3-row subsets among the first
    ``triple_rows`` rows and the last one."""
    one = np.arange(k).reshape(-1, 1)
    two = np.array(list(combinations(range(k), 2)), dtype=np.intp).reshape(-1, 2)
    pool = sorted(set(range(min(triple_rows, k))) | {k - 1})
    three = np.array(list(combinations(pool, 3)), dtype=np.intp).reshape(-1, 3)
    return one, two, three


def solve_qp(a_nom: np.ndarray, g: np.ndarray, b: np.ndarray, a_max: float,
             triple_rows: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``argmin |a - a_nom|^2  s.t.  g a <= b, |a| <= a_max`` for M independent 3-D problems.

    a_nom (M,3), g (M,K,3), b (M,K) (rows with g = 0, b >= 0 are padding). Every active set (up to three
    planes, or the sphere and up to two planes) is solved in closed form and the feasible candidate of least
    cost is returned with ``feasible`` (M,) True; else ``feasible`` False and the nominal. Exact (the problem
    is strictly convex) when all 3-plane sets are enumerated (``triple_rows`` None); with ``triple_rows`` =
    t, 3-plane vertices only among the first t rows and the last one (the caller sorts rows most binding
    first): a vertex of three lower-ranked rows is missed, and the answer is then still feasible but may
    be slightly suboptimal, or reported infeasible."""
    m_count, k_rows, _ = g.shape
    one, two, three = _active_sets(k_rows, k_rows if triple_rows is None else triple_rows)
    cands = [a_nom[:, None, :]]
    # sphere only
    nn = row_norm(a_nom)[:, None]
    cands.append((a_nom * (a_max / np.maximum(nn, 1e-300)))[:, None, :])
    # one plane
    g1 = g[:, one[:, 0]]                                           # (M,K,3)
    b1 = b[:, one[:, 0]]
    gg = np.einsum("mkc,mkc->mk", g1, g1)
    ok1 = gg > 1e-18
    lam = (np.einsum("mkc,mc->mk", g1, a_nom) - b1) / np.where(ok1, gg, 1.0)
    q1 = a_nom[:, None, :] - lam[..., None] * g1
    c1 = (b1 / np.where(ok1, gg, 1.0))[..., None] * g1
    cands.append(np.where(ok1[..., None], q1, np.nan))
    cands.append(_on_sphere(q1, c1, ok1, a_max))
    # two planes
    if len(two):
        ga, gb = g[:, two[:, 0]], g[:, two[:, 1]]
        ba, bb = b[:, two[:, 0]], b[:, two[:, 1]]
        m11 = np.einsum("mkc,mkc->mk", ga, ga)
        m12 = np.einsum("mkc,mkc->mk", ga, gb)
        m22 = np.einsum("mkc,mkc->mk", gb, gb)
        det = m11 * m22 - m12 * m12
        ok2 = det > 1e-12 * np.maximum(m11 * m22, 1e-300)
        inv = 1.0 / np.where(ok2, det, 1.0)
        ra = np.einsum("mkc,mc->mk", ga, a_nom) - ba
        rb = np.einsum("mkc,mc->mk", gb, a_nom) - bb
        la = (m22 * ra - m12 * rb) * inv
        lb = (m11 * rb - m12 * ra) * inv
        q2 = a_nom[:, None, :] - la[..., None] * ga - lb[..., None] * gb
        ca = (m22 * ba - m12 * bb) * inv
        cb = (m11 * bb - m12 * ba) * inv
        c2 = ca[..., None] * ga + cb[..., None] * gb
        cands.append(np.where(ok2[..., None], q2, np.nan))
        cands.append(_on_sphere(q2, c2, ok2, a_max))
    # three planes: the vertex
    if len(three):
        g_a, g_b, g_c = g[:, three[:, 0]], g[:, three[:, 1]], g[:, three[:, 2]]
        bc = np.stack([b[:, three[:, 0]], b[:, three[:, 1]], b[:, three[:, 2]]], axis=-1)
        bxc, cxa, axb = np.cross(g_b, g_c), np.cross(g_c, g_a), np.cross(g_a, g_b)
        det3 = np.einsum("mkc,mkc->mk", g_a, bxc)
        scale = row_norm(g_a) * row_norm(g_b) * row_norm(g_c)
        ok3 = np.abs(det3) > 1e-9 * np.maximum(scale, 1e-300)
        inv3 = 1.0 / np.where(ok3, det3, 1.0)
        v3 = (bc[..., 0:1] * bxc + bc[..., 1:2] * cxa + bc[..., 2:3] * axb) * inv3[..., None]
        cands.append(np.where(ok3[..., None], v3, np.nan))
    cand = np.concatenate(cands, axis=1)                            # (M,C,3)
    viol = np.einsum("mkc,mjc->mjk", g, cand) - b[:, None, :]       # (M,C,K)
    tol = 1e-9 * (1.0 + np.abs(b))[:, None, :]
    norm2 = np.einsum("mjc,mjc->mj", cand, cand)
    finite = np.isfinite(cand).all(axis=2)
    feas = finite & np.all(viol <= tol, axis=2) & (norm2 <= a_max * a_max * (1.0 + 1e-9))
    cost = np.einsum("mjc,mjc->mj", cand - a_nom[:, None], cand - a_nom[:, None])
    cost = np.where(feas, cost, np.inf)
    best = np.argmin(cost, axis=1)
    feasible = np.isfinite(cost[np.arange(m_count), best])
    out = cand[np.arange(m_count), best]
    return np.where(feasible[:, None], out, a_nom), feasible


def _on_sphere(q: np.ndarray, c: np.ndarray, ok: np.ndarray, a_max: float) -> np.ndarray:
    """Nearest point to q on the circle/sphere {affine set} x {|a| = a_max}: centre c (the affine set's
    minimum-norm point), radius sqrt(a_max^2 - |c|^2), in the direction q - c."""
    r2 = a_max * a_max - np.einsum("...c,...c->...", c, c)
    d = q - c
    dn = row_norm(d)
    good = ok & (r2 >= 0.0) & (dn > 1e-12)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = c + (np.sqrt(np.maximum(r2, 0.0)) / np.where(good, dn, 1.0))[..., None] * d
    return np.where(good[..., None], p, np.nan)


def solve_rows(solve, owner, g, b, weight, slack, shaped, vel, sp: SafetyParams, params: ApfParams):
    """The small QPs of the vehicles in ``solve``; the fallback for the infeasible ones."""
    a_max = params.a_max_mps2
    k = sp.max_constraints
    mine = np.zeros(len(shaped), dtype=bool)
    mine[solve] = True
    sel = np.flatnonzero(mine.take(owner))           # the rows of the vehicles solved for
    o, gs, bs = owner.take(sel), g.take(sel, axis=0), b.take(sel)
    gn = np.sqrt(np.einsum("ij,ij->i", gs, gs))
    s_norm = slack.take(sel) / np.maximum(gn, 1e-12)
    order = np.lexsort((s_norm, o))                  # by owner, most binding first
    o, gs, bs = o.take(order), gs.take(order, axis=0), bs.take(order)
    row_of = np.searchsorted(solve, o)
    rank = np.arange(len(o)) - np.searchsorted(o, solve)[row_of]
    k = min(k, int(rank.max()) + 1)                  # no more columns than the busiest vehicle needs
    keep = rank < k
    m = len(solve)
    gp = np.zeros((m, k + 1, 3))
    bp = np.ones((m, k + 1))
    gp[row_of[keep], rank[keep]] = gs[keep]
    bp[row_of[keep], rank[keep]] = bs[keep]
    # the velocity half-space v_hat . a <= (v_max - |v|)/T (the exact ball is applied afterwards)
    v = vel[solve]
    v_norm = row_norm(v)
    v_hat = np.where(v_norm[:, None] > 0.0, v / np.where(v_norm > 0.0, v_norm, 1.0)[:, None], 0.0)
    gp[:, k] = v_hat
    bp[:, k] = np.where(v_norm > 0, (params.v_max_mps - v_norm) / params.dt_s, 1.0)
    a_nom = shaped[solve]
    a = np.empty((m, 3))
    feasible = np.zeros(m, dtype=bool)
    # Closed form for the common case: the projection onto the single most violated barrier (onto its
    # circle on the a_max sphere if the projection leaves the ball). If that meets every other row it is the
    # optimum (it is optimal for a relaxation of the problem); the others go to the enumeration.
    g0, b0 = gp[:, 0], bp[:, 0]
    gg = np.einsum("ij,ij->i", g0, g0)
    lam = np.maximum(np.einsum("ij,ij->i", g0, a_nom) - b0, 0.0) / np.maximum(gg, 1e-300)
    q = a_nom - lam[:, None] * g0
    qn2 = np.einsum("ij,ij->i", q, q)
    out_ball = qn2 > a_max * a_max
    if out_ball.any():
        c = (b0 / np.maximum(gg, 1e-300))[:, None] * g0
        q = np.where(out_ball[:, None], _on_sphere(q, c, gg > 0, a_max), q)
    finite = np.isfinite(q).all(axis=1)
    ok1 = finite & np.all(np.einsum("mkc,mc->mk", gp, np.where(finite[:, None], q, 0.0))
                          <= bp + 1e-9 * (1.0 + np.abs(bp)), axis=1)
    a[ok1], feasible[ok1] = q[ok1], True
    rest = np.flatnonzero(~ok1)
    if len(rest):
        a[rest], feasible[rest] = solve_qp(a_nom[rest], gp[rest], bp[rest], a_max, _TRIPLE_ROWS)
    if not feasible.all():
        # Fallback: the safest bounded acceleration. Relax every barrier by the same margin t (in m/s^2 along
        # its normal) and find the least t for which some |a| <= a_max meets them all (bisection; t_hi is
        # met by a = 0): the acceleration that brakes away from the worst barrier as hard as the others allow.
        bad = np.flatnonzero(~feasible)
        gb, bb, nb = gp[bad], bp[bad], a_nom[bad]
        gn = row_norm(gb)
        lo = np.zeros(len(bad))
        hi = np.max(np.where(gn > 0, -bb / np.maximum(gn, 1e-12), 0.0), axis=1) + 1e-6
        best = np.zeros((len(bad), 3))
        for _ in range(_FALLBACK_BISECTIONS):
            mid = 0.5 * (lo + hi)
            a_mid, ok = solve_qp(nb, gb, bb + mid[:, None] * gn, a_max, _TRIPLE_ROWS)
            best = np.where(ok[:, None], a_mid, best)
            hi = np.where(ok, mid, hi)
            lo = np.where(ok, lo, mid)
        a_hi, ok = solve_qp(nb, gb, bb + hi[:, None] * gn, a_max, _TRIPLE_ROWS)
        a[bad] = np.where(ok[:, None], a_hi, best)
    return a, ~feasible
