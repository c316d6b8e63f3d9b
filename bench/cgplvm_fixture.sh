#!/usr/bin/env bash
# Regenerates crates/apprentice-core/tests/fixtures/cgplvm_gpy.json: synthetic demonstration weights and
# GPy's (c-)GPLVM fits on them (log-likelihood, reconstruction RMSE, fit time).
# Creates bench/.venv-gpy on first use (GPy from PyPI; tested with GPy 1.15.0,
# numpy 2.x, scipy 1.17 on Python 3.11).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
venv="$here/.venv-gpy"
source "$here/../scripts/lib/venv.sh"
ensure_venv "$venv" GPy numpy
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
"$venv/bin/python" "$here/cgplvm_fixture.py" "$here/../crates/apprentice-core/tests/fixtures/cgplvm_gpy.json"
