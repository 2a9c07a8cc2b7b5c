#!/usr/bin/env bash
# The README's test command: installs everything from scratch, lints, runs the whole suite.
# Extra arguments go to one pytest run instead (e.g. `bash tools/test.sh -m "not slow"`).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
"$PY" -m pip install -q --disable-pip-version-check -e '.[test]'
# MAVProxy for the third-party interop test; --no-deps skips its ~1 GB of GUI packages.
"$PY" -m pip install -q --disable-pip-version-check --no-deps 'mavproxy==1.8.75'
"$PY" -m ruff check .
if [ $# -gt 0 ]; then
    "$PY" -m pytest "$@"      # your selection, as given
    exit
fi
# The default run: the fast tests on both cores (pytest-xdist), then the flights one at a time, since a flight
# is a real-time run that a second test beside it would slow. Tests marked `extended` (long flights whose
# checks shorter ones cover, or that a 2-core machine cannot fly in real time) run with `-m extended`.
"$PY" -m pytest -m "not slow and not extended" -n 2
"$PY" -m pytest -m "slow and not extended" -p no:xdist
