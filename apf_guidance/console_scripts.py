"""The repository's tools as installed console commands (``[project.scripts]`` in pyproject.toml).

The tools are scripts in ``tools/`` beside the package, not a package (the README runs them as
``python3 tools/spawn_cluster.py``). Each command runs its script as ``__main__``, exactly as Python runs
it (the tools folder first on ``sys.path``), with the command's name as ``argv[0]``: the command and the
script are one program with one ``--help``, and nothing is imported before the script's own (lazy)
imports. The commands therefore need the source tree, which is how the project is installed
(``pip install -e .``); installed from a wheel without ``tools/``, a command says so in one line (exit 2).
"""

from __future__ import annotations

import sys
from pathlib import Path

TOOLS = Path(__file__).resolve().parents[1] / "tools"

# command -> script in tools/
SCRIPTS = {
    "apf-simulate": "simulate.py",
    "apf-spawn-cluster": "spawn_cluster.py",
    "apf-swarm": "swarm.py",
    "apf-set-formation": "set_formation.py",
    "apf-plot-run": "plot_run.py",
    "apf-deploy-config": "deploy_config.py",
}


def run_tool(command: str) -> int:
    """Run the script behind ``command`` with the rest of the command line; its exit status."""
    script = TOOLS / SCRIPTS[command]
    if not script.is_file():
        print(f"{command}: {script} not found: this command runs the repository's tools/{SCRIPTS[command]}; "
              "install apf-guidance from its source tree (pip install -e .)", file=sys.stderr)
        return 2
    sys.argv[0] = command   # argparse's prog (runpy.run_path would set it to the script's path)
    sys.path.insert(0, str(TOOLS))
    code = compile(script.read_bytes(), str(script), "exec")
    try:
        exec(code, {"__name__": "__main__", "__file__": str(script), "__builtins__": __builtins__})
    except SystemExit as done:
        code = done.code
        if code is None or isinstance(code, int):
            return code or 0
        print(code, file=sys.stderr)
        return 1
    return 0


def simulate() -> int:
    return run_tool("apf-simulate")


def spawn_cluster() -> int:
    return run_tool("apf-spawn-cluster")


def swarm() -> int:
    return run_tool("apf-swarm")


def set_formation() -> int:
    return run_tool("apf-set-formation")


def plot_run() -> int:
    return run_tool("apf-plot-run")


def deploy_config() -> int:
    return run_tool("apf-deploy-config")


def live() -> int:
    """``apf-live``: the live view (apf_guidance.live, a module of the package)."""
    from .live.cli import main

    return main(prog="apf-live")
