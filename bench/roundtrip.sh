#!/usr/bin/env bash
# Apprentice HTTP ask+tell (benches/http_roundtrip.rs) against Optuna ask/tell on
# SQLite (bench/optuna_sqlite.py), side by side, with the ratio per concurrency:
# our `random` run against Optuna's RandomSampler, our `ccmaes` against CmaEsSampler.
# BENCH_SECONDS (default 5) is the measured time per concurrency level.
set -euo pipefail

cd "$(dirname "$0")/.."
export BENCH_SECONDS="${BENCH_SECONDS:-5}"
venv=bench/.venv
apprentice_json=/tmp/apprentice_bench.json
optuna_json=/tmp/optuna_bench.json

source scripts/lib/venv.sh
ensure_venv "$venv" optuna
# CmaEsSampler needs the cmaes package.
"$venv/bin/python" -c "import cmaes" 2>/dev/null ||
    "$venv/bin/pip" install --quiet --disable-pip-version-check cmaes

echo "== Apprentice (cargo bench --bench http_roundtrip) =="
BENCH_JSON="$apprentice_json" cargo bench --bench http_roundtrip
echo
echo "== Optuna (bench/optuna_sqlite.py) =="
"$venv/bin/python" bench/optuna_sqlite.py "$optuna_json"
echo
echo "== Combined =="
"$venv/bin/python" - "$apprentice_json" "$optuna_json" <<'PY'
import json, sys

peer = {"random": "random", "ccmaes": "cmaes"}  # our optimizer -> Optuna sampler
apprentice = json.load(open(sys.argv[1]))["results"]
optuna = {(r["sampler"], r["mode"], r["threads"]): r["trials_per_s"]
          for r in json.load(open(sys.argv[2]))["results"]}
print("| optimizer / sampler | clients | Apprentice trials/s | ask p99 ms | Optuna SQLite trials/s "
      "| Optuna WAL trials/s | ratio vs SQLite | ratio vs WAL |")
print("|---|---:|---:|---:|---:|---:|---:|---:|")
ratio = lambda a, b: f"{a / b:.1f}x" if b else "n/a"
for r in apprentice:
    opt, k, a = r["optimizer"], r["clients"], r["trials_per_s"]
    s = peer.get(opt, opt)
    d, w = optuna.get((s, "default", k), 0.0), optuna.get((s, "wal", k), 0.0)
    print(f"| {opt} / {s} | {k} | {a:.0f} | {r['ask_p99_ms']:.2f} | {d:.1f} | {w:.1f} "
          f"| {ratio(a, d)} | {ratio(a, w)} |")
PY
