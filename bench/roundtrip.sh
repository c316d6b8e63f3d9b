#!/usr/bin/env bash
# Apprentice HTTP ask+tell against Optuna ask/tell on SQLite, side by side, with
# the ratio per concurrency: our `random` run against Optuna's RandomSampler, our
# `ccmaes` against CmaEsSampler. Two kinds of Apprentice clients: the Rust
# benchmark client (benches/http_roundtrip.rs, 1/8/32 clients) and K Python
# client processes (bench/python_roundtrip.py, PY_LEVELS, default 8); the peer
# is bench/optuna_sqlite.py. BENCH_SECONDS (default 5) is the measured time per
# level. BEFORE_BIN names an older server binary to measure first, in the same
# run, for a before/after table.
set -euo pipefail

cd "$(dirname "$0")/.."
export BENCH_SECONDS="${BENCH_SECONDS:-5}"
venv=bench/.venv
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT

source scripts/lib/venv.sh
# CmaEsSampler needs the cmaes package.
ensure_venv "$venv" optuna cmaes

cargo build --release --bin apprentice
servers=(after="$PWD/target/release/apprentice")
[[ -n "${BEFORE_BIN:-}" ]] && servers=(before="$BEFORE_BIN" "${servers[@]}")
for entry in "${servers[@]}"; do
    name=${entry%%=*} bin=${entry#*=}
    echo "== Apprentice $name, Rust clients (cargo bench --bench http_roundtrip) =="
    APPRENTICE_BIN="$bin" BENCH_JSON="$out/rust_$name.json" cargo bench --bench http_roundtrip
    echo
    echo "== Apprentice $name, Python clients (bench/python_roundtrip.py) =="
    APPRENTICE_BIN="$bin" BENCH_LEVELS="${PY_LEVELS:-8}" \
        "$venv/bin/python" bench/python_roundtrip.py "$out/python_$name.json"
    echo
done
echo "== Optuna (bench/optuna_sqlite.py) =="
"$venv/bin/python" bench/optuna_sqlite.py "$out/optuna.json"
echo
echo "== Combined (load average: $(cut -d' ' -f1-3 /proc/loadavg)) =="
"$venv/bin/python" - "$out" <<'PY'
import glob, json, os, sys

out = sys.argv[1]
peer = {"random": "random", "ccmaes": "cmaes"}  # our optimizer -> Optuna sampler
optuna = {(r["sampler"], r["mode"], r["threads"]): r["trials_per_s"]
          for r in json.load(open(os.path.join(out, "optuna.json")))["results"]}
print("| server | client | optimizer / sampler | clients | Apprentice trials/s | ask p99 ms "
      "| server CPU % | Optuna SQLite trials/s | Optuna WAL trials/s | ratio vs SQLite | ratio vs WAL |")
print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
ratio = lambda a, b: f"{a / b:.1f}x" if b else "n/a"
for name in ("before", "after"):
    for kind in ("rust", "python"):
        path = os.path.join(out, f"{kind}_{name}.json")
        if not os.path.exists(path):
            continue
        for r in json.load(open(path))["results"]:
            opt, k, a = r["optimizer"], r["clients"], r["trials_per_s"]
            s = peer.get(opt, opt)
            d, w = optuna.get((s, "default", k), 0.0), optuna.get((s, "wal", k), 0.0)
            print(f"| {name} | {kind} | {opt} / {s} | {k} | {a:.0f} | {r['ask_p99_ms']:.2f} "
                  f"| {r['server_cpu_percent']:.0f} | {d:.1f} | {w:.1f} | {ratio(a, d)} | {ratio(a, w)} |")
PY
