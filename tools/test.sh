#!/usr/bin/env bash
# The README's test command: installs everything from scratch, lints, runs the whole suite.
# Extra arguments go to pytest (e.g. `bash tools/test.sh -m "not slow"`).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
"$PY" -m pip install -q --disable-pip-version-check -e '.[test]'
# MAVProxy for the third-party interop test; --no-deps skips its ~1 GB of GUI packages.
"$PY" -m pip install -q --disable-pip-version-check --no-deps 'mavproxy==1.8.75'
"$PY" -m ruff check .
"$PY" -m pytest "$@"
