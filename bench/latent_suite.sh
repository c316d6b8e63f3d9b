#!/usr/bin/env bash
# Exact c-GPLVM fits at N = 100 vs GPy on 18 generated data sets the tests do
# not tune to (bench/latent_suite.py: 2 latent maps x 3 seeds x noise sd 0.05,
# 0.1, 0.2; the fixture's shape), same machine, same run, both single-threaded.
# Prints per set our and GPy's fit seconds, log-likelihood and iterations, the
# ratio of GPy's whole fit to ours, and the medians.
# Usage: bench/latent_suite.sh   (env: SUITE_VARIANTS=product,additive;
#   creates bench/.venv-gpy on first use)
set -euo pipefail
cd "$(dirname "$0")/.."
venv=${GPY_VENV:-bench/.venv-gpy}
source scripts/lib/venv.sh
ensure_venv "$venv" GPy numpy
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
variants="${SUITE_VARIANTS:-product,additive}"
data=/tmp/apprentice_suite_data.json
(cd bench && "../$venv/bin/python" latent_suite.py data "$data")
LATENT_DATA="$data" LATENT_VARIANTS="$variants" BENCH_JSON=/tmp/apprentice_suite_fit.json \
  CARGO_BUILD_JOBS="${CARGO_BUILD_JOBS:-1}" cargo bench --quiet --bench latent_fit > /dev/null
(cd bench && "../$venv/bin/python" latent_suite.py gpy "$data" /tmp/gpy_suite_fit.json "$variants" 2>/dev/null)
"$venv/bin/python" - "$variants" <<'PY'
import json, statistics, sys
import GPy
ours = json.load(open("/tmp/apprentice_suite_fit.json"))
peer = json.load(open("/tmp/gpy_suite_fit.json"))
print(f"GPy {GPy.__version__}, both single-threaded, exact likelihood, no latent prior")
print("CPU seconds of the whole fit; the speed-up is GPy's CPU seconds over ours")
print("| kernel | map/seed/noise | Apprentice s | iterations | Apprentice LL | GPy s | GPy LL | speed-up | LL gain |")
print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
for v in sys.argv[1].split(","):
    ratios, gains, below = [], [], 0
    for key in sorted(k for k in peer if k.startswith(v + "/")):
        a, p = ours[key], peer[key]
        ratio, gain = p["cpu_seconds"] / a["cpu_seconds"], a["log_likelihood"] - p["log_likelihood"]
        ratios.append(ratio); gains.append(gain); below += gain < 0
        print(f"| {v} | {key[len(v) + 1:]} | {a['cpu_seconds']:.3f} | {a['iterations']} | {a['log_likelihood']:.1f} | "
              f"{p['cpu_seconds']:.2f} | {p['log_likelihood']:.1f} | {ratio:.1f}x | {gain:+.1f} |")
    print(f"| {v} | **median of {len(ratios)}** | | | | | | **{statistics.median(ratios):.1f}x** "
          f"(min {min(ratios):.1f}x) | {statistics.median(gains):+.1f} ({below} below GPy) |")
PY
