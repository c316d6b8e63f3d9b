#!/usr/bin/env bash
# Eigenforce library fit time (SVD) vs NumPy on the same matrices, same run:
# N = 6000 demonstrations, T = 100 samples per dof, 2 dofs (6000 x 200) and
# 12 dofs (6000 x 1200). `cargo bench --bench eigenforce_fit` times our whole
# fit and faer's thin SVD and writes the centred forcing matrices; NumPy then
# times numpy.linalg.svd(X, full_matrices=False) on them. Both single-threaded
# (faer is built without rayon; NumPy's BLAS limited to one thread). Best of 3.
# Usage: bench/eigenforce_fit.sh   (creates bench/.venv-numpy on first use)
set -euo pipefail
cd "$(dirname "$0")/.."
venv=bench/.venv-numpy
source scripts/lib/venv.sh
ensure_venv "$venv" numpy
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
dir=$(mktemp -d)
trap 'rm -rf "$dir"' EXIT
EIGEN_DIR="$dir" CARGO_BUILD_JOBS="${CARGO_BUILD_JOBS:-1}" \
  cargo bench --quiet --bench eigenforce_fit > "$dir/ours.json"
"$venv/bin/python" - "$dir" <<'PY'
import json, sys, time
import numpy as np
d = sys.argv[1]
ours = json.load(open(f"{d}/ours.json"))
print(f"NumPy {np.__version__}, both single-threaded, best of 3")
print("| matrix | Apprentice fit s | faer thin SVD s | NumPy svd s | NumPy / faer SVD | NumPy / our fit |")
print("|---|---:|---:|---:|---:|---:|")
for dof in sorted(ours, key=int):
    o = ours[dof]
    x = np.fromfile(f"{d}/x_{dof}.f64", dtype="<f8").reshape(o["rows"], o["cols"])
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        np.linalg.svd(x, full_matrices=False)
        best = min(best, time.perf_counter() - t)
    print(f"| {o['rows']} x {o['cols']} | {o['fit_s']:.3f} | {o['svd_s']:.3f} | {best:.3f} | "
          f"{best / o['svd_s']:.2f} | {best / o['fit_s']:.2f} |")
PY
