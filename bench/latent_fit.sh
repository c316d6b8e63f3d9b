#!/usr/bin/env bash
# Fit time of our (c-)GPLVM vs GPy on the same data, same machine, same run.
# Data: the GPy fixture's generator (bench/cgplvm_fixture.py) at N = 50..800,
# Q = 2, 4 contexts, D = 45. Both sides single-threaded: our fit is; GPy's BLAS
# is limited to one thread (OMP/OPENBLAS/MKL_NUM_THREADS=1).
# Usage: bench/latent_fit.sh   (env: LATENT_N="50 100 200 400 800",
#   LATENT_VARIANTS=product,additive,gplvm, GPY_MAX_SECONDS=120; creates
#   bench/.venv-gpy with GPy + numpy on first use)
set -euo pipefail
cd "$(dirname "$0")/.."
venv=bench/.venv-gpy
source scripts/lib/venv.sh
ensure_venv "$venv" GPy numpy
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
sizes="${LATENT_N:-50 100 200 400 800}"
variants="${LATENT_VARIANTS:-product,additive,gplvm}"
data=/tmp/apprentice_latent_data.json
# shellcheck disable=SC2086
"$venv/bin/python" bench/latent_fit.py data "$data" $sizes
LATENT_DATA="$data" LATENT_VARIANTS="$variants" BENCH_JSON=/tmp/apprentice_latent_fit.json \
  CARGO_BUILD_JOBS="${CARGO_BUILD_JOBS:-1}" cargo bench --quiet --bench latent_fit
"$venv/bin/python" bench/latent_fit.py gpy "$data" /tmp/gpy_latent_fit.json "$variants" \
  "${GPY_MAX_SECONDS:-120}" 2>/dev/null
"$venv/bin/python" - "$sizes" "$variants" <<'PY'
import json, sys
import GPy
ours = json.load(open("/tmp/apprentice_latent_fit.json"))
peer = json.load(open("/tmp/gpy_latent_fit.json"))
print()
print(f"GPy {GPy.__version__}, both single-threaded")
def reached(trace, target):
    """Seconds until our best log-likelihood first reached target (None: never)."""
    return next((t for t, ll in trace if ll >= target), None)

print("| model | N | Apprentice s | Apprentice LL | GPy s (CPU s) | GPy LL | speed-up | Apprentice s to GPy's LL | speed-up at equal LL |")
print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
for v in sys.argv[2].split(","):
    for n in sys.argv[1].split():
        a = ours[f"{v}/{n}"]
        p = peer.get(f"{v}/{n}")
        if p is None:
            print(f"| {v} | {n} | {a['seconds']:.3f} | {a['log_likelihood']:.1f} | – | – | – | – | – |")
        else:
            t = reached(a["trace"], p["log_likelihood"])
            at = f"{t:.3f} | {p['seconds'] / t:.0f}x" if t else "never | –"
            print(f"| {v} | {n} | {a['seconds']:.3f} | {a['log_likelihood']:.1f} | "
                  f"{p['seconds']:.2f} ({p['cpu_seconds']:.2f}) | {p['log_likelihood']:.1f} | "
                  f"{p['seconds'] / a['seconds']:.1f}x | {at} |")
PY
