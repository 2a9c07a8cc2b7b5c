"""simulate.py and plot_run.py as a user runs them: subprocesses, exit codes, files written."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
SIMULATE = REPO / "tools" / "simulate.py"
PLOT_RUN = REPO / "tools" / "plot_run.py"


def _run(script: Path, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(script), *args], cwd=cwd, capture_output=True, text=True,
                          timeout=120)


def _small_config(tmp_path: Path, **run: float) -> Path:
    cfg = {"name": "lonely", "run": {"duration_s": 2.0, **run},
           "vehicles": [{"sysid": 7, "start_ned_m": [0, 0, -10]}],
           "formations": {"far": {"shape": "explicit", "slots_ned_m": [[100, 0, -10]]}},
           "schedule": [{"formation": "far"}]}
    path = tmp_path / "lonely.yaml"
    path.write_text(yaml.safe_dump(cfg), encoding="utf-8")
    return path


def test_formation_change_succeeds_and_writes_everything(tmp_path):
    res = _run(SIMULATE, str(REPO / "configs" / "formation_change.yaml"), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "sysid  arrive_s" in res.stdout and "result: OK" in res.stdout
    out = tmp_path / "runs" / "formation_change-improved"
    for name in ("run.mcap", "summary.txt", "trajectories_3d.png", "uav_uav_distance.png",
                 "uav_obstacle_clearance.png", "uav_threat_clearance.png", "speed_accel.png"):
        assert (out / name).stat().st_size > 1000, name
    assert "result: OK" in (out / "summary.txt").read_text()

    # plot_run redraws the same figures from the log alone.
    replot = tmp_path / "replot"
    res = _run(PLOT_RUN, str(out / "run.mcap"), "--out", str(replot), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "9 UAVs, 3001 samples" in res.stdout
    assert sorted(p.name for p in replot.glob("*.png")) == sorted(p.name for p in out.glob("*.png"))

    # ... and from the first half of the log, as a killed writer leaves it (no summary, no footer).
    cut = tmp_path / "cut" / "run.mcap"
    cut.parent.mkdir()
    data = (out / "run.mcap").read_bytes()
    cut.write_bytes(data[:len(data) // 2])
    res = _run(PLOT_RUN, str(cut), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "without the MCAP footer" in res.stderr
    samples = int(res.stdout.split(" UAVs, ")[1].split(" samples")[0])
    assert 500 < samples < 3001
    assert (cut.parent / "trajectories_3d.png").stat().st_size > 1000


def test_vehicle_that_cannot_arrive_exits_1(tmp_path):
    res = _run(SIMULATE, str(_small_config(tmp_path)), "--out", str(tmp_path / "o"), "--no-figures",
               "--variant", "traditional", cwd=tmp_path)
    assert res.returncode == 1, res.stderr
    assert "arrived 0/1" in res.stdout and "result: FAIL" in res.stdout
    assert (tmp_path / "o" / "run.mcap").exists()
    assert not list((tmp_path / "o").glob("*.png"))


def test_broken_config_exits_2_with_the_key_and_no_traceback(tmp_path):
    bad = tmp_path / "bad.yaml"
    cfg = yaml.safe_load((REPO / "configs" / "formation_change.yaml").read_text())
    cfg["params"] = {"v_max_mps": -1}
    bad.write_text(yaml.safe_dump(cfg), encoding="utf-8")
    res = _run(SIMULATE, str(bad), cwd=tmp_path)
    assert res.returncode == 2
    assert "params.v_max_mps" in res.stderr and "greater than 0" in res.stderr
    assert "Traceback" not in res.stderr
    assert not (tmp_path / "runs").exists()


def test_bad_override_and_missing_file_exit_2(tmp_path):
    res = _run(SIMULATE, str(_small_config(tmp_path)), "--beta", "-1", cwd=tmp_path)
    assert res.returncode == 2 and "beta" in res.stderr and "Traceback" not in res.stderr
    res = _run(SIMULATE, str(tmp_path / "nope.yaml"), cwd=tmp_path)
    assert res.returncode == 2 and "cannot read" in res.stderr and "Traceback" not in res.stderr


def test_help_explains_every_option(tmp_path):
    res = _run(SIMULATE, "--help", cwd=tmp_path)
    assert res.returncode == 0
    for opt in ("--variant", "--out", "--no-figures", "--beta", "traditional", "gaussian", "Exit status"):
        assert opt in res.stdout
