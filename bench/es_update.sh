#!/usr/bin/env bash
# Per-generation update time: Apprentice's ES family vs pycma, same machine, same run.
# Usage: bench/es_update.sh   (creates bench/.venv-cma with cma + numpy on first use)
set -euo pipefail
cd "$(dirname "$0")/.."
venv=bench/.venv-cma
source scripts/lib/venv.sh
ensure_venv "$venv" cma numpy
BENCH_JSON=/tmp/apprentice_es_update.json cargo bench --quiet --bench es_update
"$venv/bin/python" bench/pycma_update.py /tmp/pycma_update.json > /dev/null
"$venv/bin/python" - <<'PY'
import json
ours = json.load(open("/tmp/apprentice_es_update.json"))
peer = json.load(open("/tmp/pycma_update.json"))
print()
print(f"pycma {peer['20']['version']}")
print("| n | what | pycma ms | apprentice ccmaes ms | speed-up |")
print("|---|---|---|---|---|")
for n in ["20", "105"]:
    for what, theirs, mine in [
        ("update (tell)", "ms", f"ccmaes/{n}"),
        ("generation (ask + tell)", "generation_ms", f"ccmaes/{n}/generation"),
    ]:
        p, a = peer[n][theirs], ours[mine]
        print(f"| {n} | {what} | {p:.3f} | {a:.4f} | {p / a:.1f}x |")
PY
