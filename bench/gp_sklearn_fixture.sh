#!/usr/bin/env bash
# Regenerates tests/fixtures/gp_sklearn.json (scikit-learn GP reference values).
# Usage: bench/gp_sklearn_fixture.sh   (creates bench/.venv-sklearn on first use)
set -euo pipefail
cd "$(dirname "$0")/.."
venv=bench/.venv-sklearn
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet scikit-learn numpy
fi
"$venv/bin/python" bench/gp_sklearn_fixture.py
