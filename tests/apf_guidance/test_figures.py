"""The figure functions render real PNGs from arrays, and their distance helpers are right."""

from __future__ import annotations

import numpy as np
import pytest

from apf_guidance import figures
from apf_guidance.obstacles import Cylinders, ObstacleSet, Spheres

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def tiny_run():
    t = np.arange(0, 201) * 0.05
    k = len(t)
    pos = np.zeros((k, 3, 3))
    for i in range(3):
        pos[:, i, 0] = t                 # north
        pos[:, i, 1] = 3.0 * i - 3.0     # east
        pos[:, i, 2] = -10.0             # altitude 10 m
    threats = np.stack([np.stack([5.0 + 0 * t, 10.0 - 2 * t, -10.0 + 0 * t], axis=1)], axis=1)
    obstacles = ObstacleSet(Spheres(np.array([[5.0, 0.0, -10.0]]), np.array([1.0])),
                            Cylinders(np.array([[8.0, 4.0]]), np.array([1.0]), np.array([-20.0]), np.array([0.0])))
    return t, pos, threats, obstacles


def test_distance_helpers(tiny_run):
    t, pos, threats, obstacles = tiny_run
    nn = figures.uav_uav_distance(pos)
    np.testing.assert_allclose(nn, 3.0)
    clear = figures.uav_obstacle_clearance(pos, obstacles)
    # The middle UAV (east 0) flies through the sphere's centre: clearance -1 m there (inside, not
    # floored), 4 m at the start (5 m to the centre minus the 1 m radius).
    assert clear[:, 1].min() == pytest.approx(-1.0)
    assert clear[0, 1] == pytest.approx(4.0)
    thr = figures.uav_threat_clearance(pos, threats, np.array([0.5]))
    assert thr.shape == (len(t), 3) and thr.min() >= -0.5
    assert np.isinf(figures.uav_obstacle_clearance(pos, None)).all()
    assert np.isinf(figures.uav_threat_clearance(pos, None, None)).all()


def test_save_run_figures_writes_nonempty_pngs(tmp_path, tiny_run):
    t, pos, threats, obstacles = tiny_run
    paths = figures.save_run_figures(tmp_path / "figs", t, pos, obstacles=obstacles, threats_ned_m=threats,
                                     threat_radii_m=np.array([0.5]), rho0_m=2.0, body_size_m=0.5,
                                     sysids=(1, 2, 3), goals_ned_m=pos[-1], name="tiny")
    assert [p.name for p in paths] == ["trajectories_3d.png", "trajectories_top.png", "uav_uav_distance.png",
                                       "uav_obstacle_clearance.png", "uav_threat_clearance.png", "speed_accel.png"]
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 10_000


def test_lone_uav_without_obstacles_gets_only_the_trajectory(tmp_path):
    t = np.arange(10) * 0.1
    pos = np.zeros((10, 1, 3))
    pos[:, 0, 0] = t
    paths = figures.save_run_figures(tmp_path, t, pos, obstacles=None, threats_ned_m=None, threat_radii_m=None,
                                     rho0_m=2.0, body_size_m=0.5)
    assert [p.name for p in paths] == ["trajectories_3d.png", "trajectories_top.png", "speed_accel.png"]


def test_3d_plot_draws_altitude_up(tiny_run):
    _t, pos, threats, obstacles = tiny_run
    fig = figures.trajectories_3d(pos, obstacles, threats, sysids=(1, 2, 3))
    ax = fig.axes[0]
    line = ax.get_lines()[0]
    _x, _y, z = line.get_data_3d()
    np.testing.assert_allclose(z, 10.0)   # down -10 drawn as altitude +10
    assert ax.get_zlabel() == "altitude (m)"


def test_3d_axes_are_equal_so_spheres_look_like_spheres(tiny_run):
    _t, pos, threats, obstacles = tiny_run
    ax = figures.trajectories_3d(pos, obstacles, threats).axes[0]
    spans = np.array([np.ptp(ax.get_xlim()), np.ptp(ax.get_ylim()), np.ptp(ax.get_zlim())])
    box = np.array(ax.get_box_aspect())
    # metres per unit of box length are the same on all three axes
    np.testing.assert_allclose(spans / box, (spans / box)[0], rtol=1e-6)
    # the flat scene (everything at 10 m) still gets a readable altitude range, not a squashed scale
    assert spans[2] >= 0.25 * max(spans[0], spans[1]) * 0.99
    # everything drawn is inside the limits, the sphere's surface included
    assert ax.get_xlim()[0] <= -3.0 and ax.get_xlim()[1] >= 4.0 + 1.0


def test_top_view_has_equal_scale_and_formation_snapshots(tiny_run):
    t, pos, threats, obstacles = tiny_run
    fig = figures.trajectories_top(t, pos, obstacles, threats, goals_ned_m=pos[-1], snapshots=3)
    ax = fig.axes[0]
    assert ax.get_aspect() == 1.0
    labels = [h.get_label() for h in ax.get_legend().legend_handles]
    assert labels[-4:-1] == ["formation at t = 0 s", "formation at t = 5 s", "formation at t = 10 s"]
    assert len(ax.patches) == 2                     # the sphere's and the cylinder's footprints


def test_long_distance_series_keep_their_minimum():
    t = np.arange(20_001) * 0.01
    d = np.full((len(t), 1), 5.0)
    d[12_345, 0] = 0.2                     # a single-sample close approach
    fig = figures.distance_over_time(t, d, rho0_m=2.0, collision_m=0.5, ylabel="d", title="x")
    y = fig.axes[0].get_lines()[0].get_ydata()
    assert len(y) <= 1500 and np.min(y) == pytest.approx(0.2)


def test_speed_and_acceleration_of_a_known_motion():
    """North at v = 2 t (a = 2 m/s^2) then constant 4 m/s: |v| and |a| per UAV, from the velocities."""
    t = np.arange(0, 401) * 0.01
    v = np.zeros((len(t), 2, 3))
    v[:, 0, 0] = np.minimum(2.0 * t, 4.0)
    v[:, 1, 1] = -1.5                        # the second UAV flies west at a constant 1.5 m/s
    speed, acc = figures.speed_and_acceleration(t, v)
    np.testing.assert_allclose(speed[:, 0], np.minimum(2.0 * t, 4.0))
    np.testing.assert_allclose(speed[:, 1], 1.5)
    inside = (t > 0.05) & (t < 1.95)
    np.testing.assert_allclose(acc[inside, 0], 2.0, atol=1e-9)
    np.testing.assert_allclose(acc[t > 2.05, 0], 0.0, atol=1e-9)
    np.testing.assert_allclose(acc[:, 1], 0.0, atol=1e-9)


def test_speed_accel_figure_draws_each_uav_and_the_limit_lines():
    t = np.arange(0, 3001) * 0.01            # longer than the figure's sample budget: strided by block maxima
    v = np.zeros((len(t), 3, 3))
    v[:, :, 0] = np.sin(t)[:, None] * np.array([1.0, 2.0, 3.0])
    v[1500, 2, 0] = 9.0                      # one sample's spike must survive the striding
    fig = figures.speed_accel_over_time(t, v, v_max_mps=5.0, a_max_mps2=3.0, title="x", sysids=(4, 5, 6))
    ax_v, ax_a = fig.axes
    lines_v = [ln for ln in ax_v.get_lines() if ln.get_label().startswith("UAV")]
    assert [ln.get_label() for ln in lines_v] == ["UAV 4", "UAV 5", "UAV 6"]
    assert np.nanmax(lines_v[2].get_ydata()) == pytest.approx(9.0)
    limits = {ln.get_label() for ax in (ax_v, ax_a) for ln in ax.get_lines()} - {ln.get_label() for ln in lines_v}
    assert {"v_max = 5 m/s", "a_max = 3 m/s^2"} <= limits
    assert ax_v.get_ylim()[1] >= 9.0 and ax_a.get_ylim()[1] >= 3.0
    assert len(ax_a.get_lines()) == 4        # three UAVs and the a_max line
