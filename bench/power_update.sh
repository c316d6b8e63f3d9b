#!/usr/bin/env bash
# PoWER update time: Apprentice's `power` vs the same update in NumPy, same machine, same run.
# Usage: bench/power_update.sh   (creates bench/.venv-numpy with numpy on first use)
set -euo pipefail
cd "$(dirname "$0")/.."
venv=bench/.venv-numpy
source scripts/lib/venv.sh
ensure_venv "$venv" numpy
BENCH_JSON=/tmp/apprentice_power_update.json cargo bench --quiet --bench power_update
"$venv/bin/python" bench/power_update.py /tmp/numpy_power_update.json > /dev/null
"$venv/bin/python" - <<'PY'
import json
ours = json.load(open("/tmp/apprentice_power_update.json"))
peer = json.load(open("/tmp/numpy_power_update.json"))
print()
print(f"numpy {peer['version']}")
print("| n | numpy ms/update | apprentice power ms/update | speed-up |")
print("|---|---|---|---|")
for n in ["10", "100", "1000"]:
    p, a = peer[n], ours[n]
    print(f"| {n} | {p:.4f} | {a:.4f} | {p / a:.1f}x |")
PY
