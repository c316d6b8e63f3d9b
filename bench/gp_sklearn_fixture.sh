#!/usr/bin/env bash
# Regenerates crates/apprentice-core/tests/fixtures/gp_sklearn.json (scikit-learn GP reference values).
# Usage: bench/gp_sklearn_fixture.sh   (creates bench/.venv-sklearn on first use)
set -euo pipefail
cd "$(dirname "$0")/.."
venv=bench/.venv-sklearn
source scripts/lib/venv.sh
ensure_venv "$venv" scikit-learn numpy
"$venv/bin/python" bench/gp_sklearn_fixture.py
