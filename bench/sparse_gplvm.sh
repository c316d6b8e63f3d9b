#!/usr/bin/env bash
# Sparse c-GPLVM (`inducing: M`) vs GPy's SparseGPLVM (same collapsed bound,
# VarDTC) on the same data, same machine, same run: fit time, the bound, and
# held-out reconstruction (encode + decode of held-out demonstrations against
# their noise-free weights, the same encoder cost on both sides).
# Data: the GPy fixture's generator (bench/cgplvm_fixture.py) at N + 200
# demonstrations, the last 200 held out; Q = 2, 4 contexts, D = 45. Both sides
# single-threaded (GPy's BLAS limited to one thread).
# Usage: bench/sparse_gplvm.sh   (env: SPARSE_N="800 2000", SPARSE_M=40,
#   SPARSE_VARIANTS=product,additive; creates bench/.venv-gpy on first use)
set -euo pipefail
cd "$(dirname "$0")/.."
venv=${GPY_VENV:-bench/.venv-gpy}
source scripts/lib/venv.sh
ensure_venv "$venv" GPy numpy scipy
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
sizes="${SPARSE_N:-800 2000}"
m="${SPARSE_M:-40}"
variants="${SPARSE_VARIANTS:-product,additive}"
data=/tmp/apprentice_sparse_data.json
# shellcheck disable=SC2086
(cd bench && "../$venv/bin/python" sparse_gplvm.py data "$data" 200 $sizes)
LATENT_DATA="$data" LATENT_VARIANTS="$variants" LATENT_INDUCING="$m" \
  BENCH_JSON=/tmp/apprentice_sparse_fit.json \
  CARGO_BUILD_JOBS="${CARGO_BUILD_JOBS:-1}" cargo bench --quiet --bench latent_fit
(cd bench && "../$venv/bin/python" sparse_gplvm.py gpy "$data" /tmp/gpy_sparse_fit.json "$m" "$variants")
"$venv/bin/python" - "$sizes" "$variants" "$m" <<'PY'
import json, sys
import GPy
ours = json.load(open("/tmp/apprentice_sparse_fit.json"))
peer = json.load(open("/tmp/gpy_sparse_fit.json"))
print()
print(f"GPy {GPy.__version__} SparseGPLVM, M = {sys.argv[3]} inducing inputs on both sides, single-threaded")
print("CPU seconds of the fit (wall in brackets); the speed-up is GPy's CPU seconds over ours")
print("| kernel | N | Apprentice s | Apprentice bound | Apprentice held-out RMSE | GPy s | GPy bound | GPy held-out RMSE | speed-up |")
print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
for v in sys.argv[2].split(","):
    for n in sys.argv[1].split():
        a, p = ours[f"{v}/{n}"], peer.get(f"{v}/{n}")
        if p is None:
            continue
        print(f"| {v} | {n} | {a['cpu_seconds']:.2f} ({a['seconds']:.2f}) | {a['log_likelihood']:.1f} | {a['held_out_rmse']:.4f} | "
              f"{p['cpu_seconds']:.2f} ({p['seconds']:.2f}) | {p['log_likelihood']:.1f} | {p['held_out_rmse']:.4f} | "
              f"{p['cpu_seconds'] / a['cpu_seconds']:.1f}x |")
PY
