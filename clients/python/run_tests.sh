#!/usr/bin/env bash
# Runs the client's test suite in clients/python/.venv (created on first use).
# Arguments go to pytest, e.g.  ./run_tests.sh -m "not models" -k loop
# The tests start the server binary from $APPRENTICE_BIN, else target/{release,debug}/apprentice
# of the repo (building it with cargo if neither exists).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cd "$here"
python="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    "$python" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --disable-pip-version-check --editable ".[test]"
exec .venv/bin/python -m pytest "$@"
