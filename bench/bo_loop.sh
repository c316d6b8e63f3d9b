#!/usr/bin/env bash
# bo-ucb in the sequential ask -> tell loop (bench/bo_loop.py) through the release
# server, against Optuna's GPSampler in the same loop; N = 10..2000 completed
# trials on a 2 + 4-D problem. BO_LEVELS (default 10,50,100,200,500,1000,2000),
# BO_OPTUNA_LOOP and BO_OPTUNA_FIXED_ASKS tune the run; BO_SPLIT=1 adds the
# acquisition's own p50 (read from the run summary); BO_OURS_ONLY=1 runs
# Apprentice's side only (numpy only), against $APPRENTICE_BIN if set. Writes
# /tmp/bo_loop.json.
set -euo pipefail

cd "$(dirname "$0")/.."
venv=bench/.venv-gp
source scripts/lib/venv.sh
if [ "${BO_OURS_ONLY:-0}" = 1 ]; then
    venv=bench/.venv
    ensure_venv "$venv" numpy
else
    # GPSampler needs torch (and scipy); without greenlet it runs 2-3x slower.
    ensure_venv "$venv" optuna torch scipy greenlet
fi

[ -n "${APPRENTICE_BIN:-}" ] || cargo build --release --locked --bin apprentice
source scripts/lib/server.sh
start_server "$(mktemp -d)/bo_loop.db"
echo "server at $url"
"$venv/bin/python" bench/bo_loop.py "$url" /tmp/bo_loop.json
