#!/usr/bin/env bash
# The README's main command: installs the package, then flies the nine-UAV formation-change scenario
# over MAVLink (emulator + nine guidance processes) and prints the summary. Extra arguments go to
# spawn_cluster.py (e.g. `bash tools/demo.sh --flavor ardupilot`). It flies with `--speedup auto` unless
# given a --speedup: a run that was not real time on this machine is flown again at 0.5x, then 0.25x, each
# attempt with its own folder and summary. Exit status as spawn_cluster.py (the last attempt's): 0 OK,
# 1 FAIL, 2 bad arguments, 3 not real time at any pace, 130/143 interrupted.
# A ground station started before or during the run (QGroundControl, `mavproxy.py --master
# udpin:127.0.0.1:14550`) sees every vehicle: the run forwards its ground-station traffic there.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
"$PY" -m pip install -q --disable-pip-version-check -e .
pace=(--speedup auto)
for a in "$@"; do
    case "$a" in --speedup|--speedup=*) pace=() ;; esac
done
exec "$PY" tools/spawn_cluster.py --n 9 "${pace[@]}" "$@"
