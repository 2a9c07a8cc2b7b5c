"""The console commands of pyproject's [project.scripts]: every entry point resolves, and ``--help`` of each
runs (as its tools/ script, under the command's name) without loading the heavy modules before parsing."""

from __future__ import annotations

import importlib
import importlib.metadata
import os
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SCRIPTS = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
HEAVY = ("numpy", "scipy", "pymavlink", "pydantic", "matplotlib")
# what --help still loads, said rather than hidden: simulate's variant choices come from apf_guidance.params
# (numpy); the emulator's defaults and flavour choices from its pydantic config and flavour classes
HEAVY_OK = {"apf-simulate": {"numpy"}, "sim-autopilot": {"numpy", "pydantic", "pymavlink"}}


def _help(name: str) -> subprocess.CompletedProcess:
    """``NAME --help`` through its entry point, as the console script pip generates calls it."""
    module, func = SCRIPTS[name].split(":")
    code = f"import sys; sys.argv = [{name!r}, '--help']; from {module} import {func}; sys.exit({func}())"
    return subprocess.run([sys.executable, "-X", "importtime", "-c", code], capture_output=True, text=True,
                          timeout=120, cwd=REPO, env=ENV)


def test_every_entry_point_resolves_to_a_callable():
    assert {"apf-guidance", "sim-autopilot", "apf-live", "apf-simulate", "apf-spawn-cluster", "apf-swarm",
            "apf-set-formation", "apf-plot-run"} <= set(SCRIPTS)
    for name, target in SCRIPTS.items():
        module, func = target.split(":")
        assert callable(getattr(importlib.import_module(module), func)), name
    from apf_guidance import console_scripts

    for name, script in console_scripts.SCRIPTS.items():
        assert (console_scripts.TOOLS / script).is_file(), name
        assert SCRIPTS[name] == f"apf_guidance.console_scripts:{script.removesuffix('.py')}", name


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_help_of_each_command_runs_and_loads_nothing_heavy(name):
    t0 = time.perf_counter()
    res = _help(name)
    wall = time.perf_counter() - t0
    assert res.returncode == 0, res.stderr[-2000:]
    assert "usage:" in res.stdout and "--help" in res.stdout, res.stdout
    if name.startswith("apf-") and name != "apf-guidance":
        assert f"usage: {name}" in res.stdout, res.stdout[:200]   # the command's own name, not the script's
    loaded = {line.split("|")[-1].strip() for line in res.stderr.splitlines() if line.startswith("import time:")}
    heavy = {h for h in HEAVY if h in loaded} - HEAVY_OK.get(name, set())
    assert not heavy, f"{name} --help loads {sorted(heavy)} before parsing"
    print(f"{name} --help: {wall:.2f} s wall (with -X importtime)")


def test_a_command_without_the_source_tree_says_so(monkeypatch, tmp_path, capsys):
    from apf_guidance import console_scripts

    monkeypatch.setattr(console_scripts, "TOOLS", tmp_path)
    assert console_scripts.run_tool("apf-plot-run") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "tools/plot_run.py" in err and "pip install -e ." in err


def test_installed_commands_run():
    """The commands pip generated, when this checkout's [project.scripts] is what is installed."""
    try:
        installed = {ep.name for ep in importlib.metadata.entry_points(group="console_scripts")
                     if ep.value.startswith(("apf_guidance", "sim_autopilot"))}
    except Exception as err:  # noqa: BLE001 - no metadata at all
        pytest.skip(f"no installed apf-guidance metadata: {err}")
    missing = sorted(set(SCRIPTS) - installed)
    if missing:
        pytest.skip(f"the installed apf-guidance predates {missing} (run pip install -e . to install them)")
    for name in ("apf-plot-run", "apf-live"):
        exe = shutil.which(name)
        if exe is None:
            pytest.skip(f"{name} is installed but not on PATH")
        res = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=120, env=ENV)
        assert res.returncode == 0 and f"usage: {name}" in res.stdout, res
