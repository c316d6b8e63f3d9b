#!/usr/bin/env bash
# Peer check of the shared GPLVM with a back constraint on the human: our fit
# (apprentice-sim shared-gplvm --peer, release build) and GPy's on the same paired
# data (bench/shared_gplvm_gpy.py); prints both log-likelihoods at convergence
# and the fit-time ratio. Creates bench/.venv-gpy on first use (GPy from PyPI;
# tested with GPy 1.16.0, numpy 2.4, scipy 1.17 on Python 3.11).
# Usage: bench/shared_gplvm_gpy.sh [SEED] [MAX_ITERS]
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$here/.."
seed="${1:-1}"
iters="${2:-1000}"
venv="$here/.venv-gpy"
source "$root/scripts/lib/venv.sh"
ensure_venv "$venv" GPy numpy
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
(cd "$root" && cargo build --quiet --release -p apprentice-sim)
data="$(mktemp -d)"
trap 'rm -rf "$data"' EXIT
"$root/target/release/apprentice-sim" shared-gplvm --seed "$seed" --peer "$data" --peer-iters "$iters"
"$venv/bin/python" "$here/shared_gplvm_gpy.py" "$data"
