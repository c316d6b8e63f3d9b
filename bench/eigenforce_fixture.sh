#!/usr/bin/env bash
# Regenerates crates/apprentice-core/tests/fixtures/eigenforce_numpy.json: DMP
# weights, their forcing matrices and NumPy's thin SVD of each (joint,
# independent and grouped libraries, centred and not). Creates
# bench/.venv-numpy on first use (numpy from PyPI).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
venv="$here/.venv-numpy"
source "$here/../scripts/lib/venv.sh"
ensure_venv "$venv" numpy
"$venv/bin/python" "$here/eigenforce_fixture.py" "$here/../crates/apprentice-core/tests/fixtures/eigenforce_numpy.json"
