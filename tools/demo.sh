#!/usr/bin/env bash
# The README's main command: installs the package, then flies the nine-UAV formation-change scenario
# over MAVLink (emulator + nine guidance processes) and prints the summary. Extra arguments go to
# spawn_cluster.py (e.g. `bash tools/demo.sh --flavor ardupilot`).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
"$PY" -m pip install -q --disable-pip-version-check -e .
exec "$PY" tools/spawn_cluster.py --n 9 "$@"
