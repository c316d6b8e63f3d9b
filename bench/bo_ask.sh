#!/usr/bin/env bash
# bo-ucb ask latency over HTTP vs Optuna's GPSampler ask on the same data
# (bench/bo_ask.py), N = 10..500 completed observations on a 2 + 4-D problem.
# BO_LEVELS (default 10,50,100,200,500) and BO_ASKS (default 20) tune the run.
# Writes /tmp/bo_ask.json and the plot docs/bo_ask.svg. BO_OURS_ONLY=1 runs
# Apprentice's side only (no torch), against $APPRENTICE_BIN if set.
set -euo pipefail

cd "$(dirname "$0")/.."
venv=bench/.venv-gp
out=/tmp/bo_ask.json

source scripts/lib/venv.sh
if [ "${BO_OURS_ONLY:-0}" = 1 ]; then
    # Apprentice's side only: the script imports optuna but never runs GPSampler.
    venv=bench/.venv
    ensure_venv "$venv" optuna
else
    # GPSampler needs torch (and scipy); without greenlet it runs 2-3x slower.
    ensure_venv "$venv" optuna torch scipy greenlet
fi

cargo build --release --locked --bin apprentice
source scripts/lib/server.sh
start_server "$(mktemp -d)/bo_ask.db"
echo "server at $url"
if [ "${BO_OURS_ONLY:-0}" = 1 ]; then
    "$venv/bin/python" bench/bo_ask.py "$url"
else
    echo "torch threads: $("$venv/bin/python" -c 'import torch; print(torch.get_num_threads())')"
    "$venv/bin/python" bench/bo_ask.py "$url" "$out"
    "$venv/bin/python" bench/plot_lines.py "$out" docs/bo_ask.svg
fi
