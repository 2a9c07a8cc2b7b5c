"""The paper's figures from arrays: 3D trajectories (equal axes), a top view, distance-over-time plots,
speed and acceleration over time (matplotlib, Agg).

Inputs are NED metres (z down), as logged; plots are drawn in a right-handed east / north / altitude
frame (altitude = -down) so "up" is up. Nothing here reads files or runs the simulation: callers pass
arrays (from a roll-out or :func:`apf_guidance.logging_mcap.read_run`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from .metrics import nearest_neighbour_distance  # noqa: E402
from .obstacles import ObstacleSet  # noqa: E402

_MAX_SAMPLES = 1500  # time samples drawn per line (longer runs are strided; distances keep their minima)


def _enu(pos_ned_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """East, north, altitude of NED points (...,3)."""
    return pos_ned_m[..., 1], pos_ned_m[..., 0], -pos_ned_m[..., 2]


def _stride(k: int) -> int:
    return max(1, int(np.ceil(k / _MAX_SAMPLES)))


def uav_obstacle_clearance(pos_ned_m: np.ndarray, obstacles: ObstacleSet | None) -> np.ndarray:
    """(K,N) clearance from each UAV centre to the nearest static obstacle surface (inf: none)."""
    k, n, _ = pos_ned_m.shape
    if obstacles is None or not len(obstacles):
        return np.full((k, n), np.inf)
    flat = pos_ned_m.reshape(-1, 3)
    ok = np.all(np.isfinite(flat), axis=1)
    out = np.full(k * n, np.nan)
    if ok.any():
        out[ok] = obstacles.clearance(flat[ok])[0].min(axis=1)
    return out.reshape(k, n)


def uav_threat_clearance(pos_ned_m: np.ndarray, threats_ned_m: np.ndarray | None,
                         threat_radii_m: np.ndarray | None) -> np.ndarray:
    """(K,N) clearance from each UAV centre to the nearest moving threat's surface (inf: none)."""
    k, n, _ = pos_ned_m.shape
    if threats_ned_m is None or threats_ned_m.shape[1] == 0:
        return np.full((k, n), np.inf)
    d = np.linalg.norm(pos_ned_m[:, :, None, :] - threats_ned_m[:, None, :, :], axis=3)
    return (d - np.asarray(threat_radii_m)[None, None, :]).min(axis=2)


def uav_uav_distance(pos_ned_m: np.ndarray) -> np.ndarray:
    """(K,N) distance from each UAV to its nearest neighbour (inf for a lone UAV)."""
    return nearest_neighbour_distance(pos_ned_m)


def _sphere_mesh(c: np.ndarray, r: float, res: int = 14) -> tuple[np.ndarray, ...]:
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, res), np.linspace(0, np.pi, res // 2 + 1))
    north = c[0] + r * np.cos(u) * np.sin(v)
    east = c[1] + r * np.sin(u) * np.sin(v)
    alt = -c[2] + r * np.cos(v)
    return east, north, alt


def _cylinder_mesh(ne: np.ndarray, r: float, top_down: float, bottom_down: float,
                   res: int = 20) -> tuple[np.ndarray, ...]:
    u, h = np.meshgrid(np.linspace(0, 2 * np.pi, res), np.array([-bottom_down, -top_down]))
    return ne[1] + r * np.sin(u), ne[0] + r * np.cos(u), h


def trajectories_3d(pos_ned_m: np.ndarray, obstacles: ObstacleSet | None = None,
                    threats_ned_m: np.ndarray | None = None, sysids: Sequence[int] | None = None,
                    goals_ned_m: np.ndarray | None = None, title: str = "UAV trajectories") -> Figure:
    """3D trajectories (paper Fig. 5/8/12/16): UAV paths (K,N,3), start dots, final-goal crosses,
    obstacles as grey spheres / cylinders, threat paths (K,M,3) as red dashed lines. NED in, ENU drawn."""
    fig = plt.figure(figsize=(8, 6.5))
    ax = fig.add_subplot(projection="3d")
    k, n, _ = pos_ned_m.shape
    s = _stride(k)
    cmap = plt.get_cmap("viridis" if n > 10 else "tab10")
    for i in range(n):
        e, nn, a = _enu(pos_ned_m[::s, i])
        colour = cmap(i / max(n - 1, 1)) if n > 10 else cmap(i % 10)
        label = f"UAV {sysids[i]}" if sysids is not None and n <= 10 else None
        ax.plot(e, nn, a, lw=0.9, color=colour, label=label)
        first = np.flatnonzero(np.all(np.isfinite(pos_ned_m[:, i]), axis=1))
        if len(first):
            e0, n0, a0 = _enu(pos_ned_m[first[0], i])
            ax.scatter([e0], [n0], [a0], color=colour, s=10)
    if goals_ned_m is not None:
        e, nn, a = _enu(np.asarray(goals_ned_m).reshape(-1, 3))
        ax.scatter(e, nn, a, marker="x", color="green", s=18, label="goal")
    if obstacles is not None:
        for c, r in zip(obstacles.spheres.centres_m, obstacles.spheres.radii_m, strict=True):
            ax.plot_surface(*_sphere_mesh(c, r), color="grey", alpha=0.45, linewidth=0)
        cy = obstacles.cylinders
        for ne, r, top, bot in zip(cy.axes_ne_m, cy.radii_m, cy.tops_down_m, cy.bottoms_down_m, strict=True):
            ax.plot_surface(*_cylinder_mesh(ne, r, top, bot), color="dimgrey", alpha=0.45, linewidth=0)
    if threats_ned_m is not None:
        for j in range(threats_ned_m.shape[1]):
            e, nn, a = _enu(threats_ned_m[::s, j])
            ax.plot(e, nn, a, "r--", lw=1.4, label="threat" if j == 0 else None)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_zlabel("altitude (m)")
    _equal_axes_3d(ax, _extent(pos_ned_m, obstacles, threats_ned_m, goals_ned_m))
    ax.set_title(title)
    handles, _labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    return fig


def _extent(pos_ned_m: np.ndarray, obstacles: ObstacleSet | None, threats_ned_m: np.ndarray | None,
            goals_ned_m: np.ndarray | None) -> np.ndarray:
    """(2,3) lower and upper corners, east/north/altitude, of everything drawn (obstacles by their surface)."""
    pts = [np.stack(_enu(pos_ned_m.reshape(-1, 3)), axis=1)]
    if goals_ned_m is not None:
        pts.append(np.stack(_enu(np.asarray(goals_ned_m, float).reshape(-1, 3)), axis=1))
    if threats_ned_m is not None and threats_ned_m.size:
        pts.append(np.stack(_enu(threats_ned_m.reshape(-1, 3)), axis=1))
    if obstacles is not None:
        sp = obstacles.spheres
        for c, r in zip(sp.centres_m, sp.radii_m, strict=True):
            e, n, a = _enu(np.asarray(c, float))
            pts.append(np.array([[e - r, n - r, a - r], [e + r, n + r, a + r]]))
        cy = obstacles.cylinders
        for ne, r, top, bot in zip(cy.axes_ne_m, cy.radii_m, cy.tops_down_m, cy.bottoms_down_m, strict=True):
            pts.append(np.array([[ne[1] - r, ne[0] - r, -bot], [ne[1] + r, ne[0] + r, -top]]))
    allp = np.concatenate(pts)
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    if not len(allp):
        return np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    return np.stack([allp.min(axis=0), allp.max(axis=0)])


def _equal_axes_3d(ax, extent: np.ndarray, min_height_fraction: float = 0.25) -> None:
    """One metre is as long on every axis (spheres look like spheres): limits around the data, a box
    aspect proportional to them; a flat scene gets a taller altitude range rather than a squashed scale."""
    lo, hi = extent[0].astype(float), extent[1].astype(float)
    span = np.maximum(hi - lo, 1e-6)
    horiz = max(span[0], span[1], 1.0)
    span = np.maximum(span, [1.0, 1.0, min_height_fraction * horiz])
    pad = 0.05 * span.max()
    mid = 0.5 * (lo + hi)
    lo, hi = mid - span / 2 - pad, mid + span / 2 + pad
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(tuple(hi - lo))


def trajectories_top(t_s: np.ndarray, pos_ned_m: np.ndarray, obstacles: ObstacleSet | None = None,
                     threats_ned_m: np.ndarray | None = None, goals_ned_m: np.ndarray | None = None,
                     title: str = "UAV trajectories, top view", snapshots: int = 4) -> Figure:
    """Top view (east right, north up, equal scale): paths, obstacles as their footprints, threat paths,
    the final goals, and the formation at ``snapshots`` instants (start, evenly spaced, end), so a
    rectangle-to-cross change reads at a glance."""
    fig, ax = plt.subplots(figsize=(7.5, 7))
    k, n, _ = pos_ned_m.shape
    s = _stride(k)
    cmap = plt.get_cmap("viridis" if n > 10 else "tab10")
    for i in range(n):
        colour = cmap(i / max(n - 1, 1)) if n > 10 else cmap(i % 10)
        ax.plot(pos_ned_m[::s, i, 1], pos_ned_m[::s, i, 0], lw=0.8, color=colour, alpha=0.8)
    if obstacles is not None:
        for c, r in zip(obstacles.spheres.centres_m, obstacles.spheres.radii_m, strict=True):
            ax.add_patch(plt.Circle((c[1], c[0]), r, color="grey", alpha=0.45))
        for ne, r in zip(obstacles.cylinders.axes_ne_m, obstacles.cylinders.radii_m, strict=True):
            ax.add_patch(plt.Circle((ne[1], ne[0]), r, color="dimgrey", alpha=0.45))
    if threats_ned_m is not None:
        for j in range(threats_ned_m.shape[1]):
            ax.plot(threats_ned_m[::s, j, 1], threats_ned_m[::s, j, 0], "r--", lw=1.2,
                    label="threat" if j == 0 else None)
    markers = "osD^v<>p"
    if k and snapshots > 0:
        idx = np.unique(np.linspace(0, k - 1, max(2, snapshots)).round().astype(int))
        for m, j in enumerate(idx):
            p = pos_ned_m[j]
            ok = np.all(np.isfinite(p), axis=1)
            ax.scatter(p[ok, 1], p[ok, 0], s=22, marker=markers[m % len(markers)], facecolors="none",
                       edgecolors=f"C{m % 10}", lw=1.1, label=f"formation at t = {t_s[j]:.0f} s")
    if goals_ned_m is not None:
        g = np.asarray(goals_ned_m).reshape(-1, 3)
        ax.scatter(g[:, 1], g[:, 0], marker="x", color="green", s=22, label="final goal")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    return fig


def distance_over_time(t_s: np.ndarray, distance_m: np.ndarray, *, rho0_m: float | None, collision_m: float,
                       ylabel: str, title: str, sysids: Sequence[int] | None = None) -> Figure:
    """Distance (K,N) per UAV over time with the safety line rho0 and the collision line
    (paper Fig. 6/7/9/10/11/13/14/15/17/18). Infinite distances (no obstacle, lone UAV) are not drawn."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    d = np.asarray(distance_m, float).reshape(len(t_s), -1)
    n = d.shape[1]
    # Strided lines would hide the closest approach, so draw the per-block minimum.
    s = _stride(len(t_s))
    if s > 1:
        blocks = -(-len(t_s) // s)
        padded = np.full((blocks * s, n), np.inf)
        padded[:len(t_s)] = np.where(np.isnan(d), np.inf, d)
        d_plot, t_plot = padded.reshape(blocks, s, n).min(axis=1), t_s[::s]
    else:
        d_plot, t_plot = d, t_s
    d_plot = np.where(np.isfinite(d_plot), d_plot, np.nan)
    cmap = plt.get_cmap("viridis" if n > 10 else "tab10")
    for i in range(n):
        colour = cmap(i / max(n - 1, 1)) if n > 10 else cmap(i % 10)
        label = f"UAV {sysids[i]}" if sysids is not None and n <= 10 else None
        ax.plot(t_plot, d_plot[:, i], lw=0.9, color=colour, label=label)
    if rho0_m is not None:
        ax.axhline(rho0_m, color="orange", ls="--", lw=1.2, label=f"safety rho0 = {rho0_m:g} m")
    ax.axhline(collision_m, color="red", ls="-", lw=1.2, label=f"collision = {collision_m:g} m")
    finite = d_plot[np.isfinite(d_plot)]
    if finite.size:
        ax.set_ylim(0.0, max(float(finite.max()), rho0_m or 0.0, collision_m) * 1.15)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=7, ncol=2)
    fig.tight_layout()
    return fig


def speed_and_acceleration(t_s: np.ndarray, vel_ned_mps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K,N) speed |v| and acceleration |dv/dt| per UAV; the acceleration from the velocity's central
    differences in time (what the vehicle did, not what it was told), NaN where a sample is missing."""
    t = np.asarray(t_s, float)
    v = np.asarray(vel_ned_mps, float).reshape(len(t), -1, 3)
    speed = np.linalg.norm(v, axis=2)
    if len(t) < 2:
        return speed, np.full_like(speed, np.nan)
    acc = np.gradient(v, t, axis=0)
    return speed, np.linalg.norm(acc, axis=2)


def speed_accel_over_time(t_s: np.ndarray, vel_ned_mps: np.ndarray, *, v_max_mps: float | None,
                          a_max_mps2: float | None, title: str, sysids: Sequence[int] | None = None) -> Figure:
    """Per-UAV speed |v| (top) and acceleration |a| (bottom) over time with the v_max and a_max lines."""
    t = np.asarray(t_s, float)
    speed, acc = speed_and_acceleration(t, vel_ned_mps)
    n = speed.shape[1]
    s = _stride(len(t))
    if s > 1:   # strided, each block drawn as its maximum: a peak above a limit is never hidden
        blocks = -(-len(t) // s)

        def peak(a: np.ndarray) -> np.ndarray:
            padded = np.full((blocks * s, n), -np.inf)
            padded[:len(t)] = np.where(np.isnan(a), -np.inf, a)
            m = padded.reshape(blocks, s, n).max(axis=1)
            return np.where(np.isfinite(m), m, np.nan)

        speed, acc, t = peak(speed), peak(acc), t[::s]
    fig, (ax_v, ax_a) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    cmap = plt.get_cmap("viridis" if n > 10 else "tab10")
    for i in range(n):
        colour = cmap(i / max(n - 1, 1)) if n > 10 else cmap(i % 10)
        label = f"UAV {sysids[i]}" if sysids is not None and n <= 10 else None
        ax_v.plot(t, speed[:, i], lw=0.9, color=colour, label=label)
        ax_a.plot(t, acc[:, i], lw=0.9, color=colour)
    for ax, limit, name, unit, data in ((ax_v, v_max_mps, "v_max", "m/s", speed),
                                        (ax_a, a_max_mps2, "a_max", "m/s^2", acc)):
        if limit is not None:
            ax.axhline(limit, color="red", ls="--", lw=1.2, label=f"{name} = {limit:g} {unit}")
        finite = data[np.isfinite(data)]
        top = max(float(finite.max()) if finite.size else 0.0, limit or 0.0)
        ax.set_ylim(0.0, top * 1.15 if top > 0 else 1.0)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper right", fontsize=7, ncol=2)
    ax_v.set_ylabel("speed |v| (m/s)")
    ax_a.set_ylabel("acceleration |a| (m/s^2)")
    ax_a.set_xlabel("time (s)")
    ax_v.set_title(title)
    fig.tight_layout()
    return fig


def save_run_figures(out_dir: str | Path, t_s: np.ndarray, pos_ned_m: np.ndarray, *,
                     obstacles: ObstacleSet | None, threats_ned_m: np.ndarray | None,
                     threat_radii_m: np.ndarray | None, rho0_m: float, body_size_m: float,
                     sysids: Sequence[int] | None = None, goals_ned_m: np.ndarray | None = None,
                     name: str = "run", dpi: int = 110, vel_ned_mps: np.ndarray | None = None,
                     v_max_mps: float | None = None, a_max_mps2: float | None = None) -> list[Path]:
    """Write the run's figures as PNGs into ``out_dir`` and return their paths.

    Always the 3D trajectories (equal axes) and their top view with formation snapshots, and the UAV-UAV
    nearest-neighbour distance (collision line: the body size c); the UAV-obstacle and UAV-threat clearances
    (collision line c/2) when there are any; speed and acceleration over time (v_max, a_max lines) when
    there are two samples or more (velocities from ``vel_ned_mps``, else from the positions).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figs: list[tuple[str, Figure]] = [
        ("trajectories_3d", trajectories_3d(pos_ned_m, obstacles, threats_ned_m, sysids, goals_ned_m,
                                            title=f"{name}: trajectories")),
        ("trajectories_top", trajectories_top(t_s, pos_ned_m, obstacles, threats_ned_m, goals_ned_m,
                                              title=f"{name}: top view"))]
    if len(pos_ned_m[0]) > 1:
        figs.append(("uav_uav_distance", distance_over_time(
            t_s, uav_uav_distance(pos_ned_m), rho0_m=rho0_m, collision_m=body_size_m,
            ylabel="nearest UAV distance (m)", title=f"{name}: UAV-UAV distance", sysids=sysids)))
    if obstacles is not None and len(obstacles):
        figs.append(("uav_obstacle_clearance", distance_over_time(
            t_s, uav_obstacle_clearance(pos_ned_m, obstacles), rho0_m=rho0_m, collision_m=body_size_m / 2,
            ylabel="clearance to nearest obstacle (m)", title=f"{name}: UAV-obstacle clearance", sysids=sysids)))
    if threats_ned_m is not None and threats_ned_m.shape[1]:
        figs.append(("uav_threat_clearance", distance_over_time(
            t_s, uav_threat_clearance(pos_ned_m, threats_ned_m, threat_radii_m), rho0_m=rho0_m,
            collision_m=body_size_m / 2, ylabel="clearance to nearest threat (m)",
            title=f"{name}: UAV-threat clearance", sysids=sysids)))
    if len(t_s) >= 2:
        vel = vel_ned_mps if vel_ned_mps is not None else np.gradient(np.asarray(pos_ned_m, float),
                                                                      np.asarray(t_s, float), axis=0)
        figs.append(("speed_accel", speed_accel_over_time(t_s, vel, v_max_mps=v_max_mps, a_max_mps2=a_max_mps2,
                                                          title=f"{name}: speed and acceleration", sysids=sysids)))
    paths = []
    for stem, fig in figs:
        p = out / f"{stem}.png"
        fig.savefig(p, dpi=dpi)
        plt.close(fig)
        paths.append(p)
    return paths
