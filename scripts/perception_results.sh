#!/usr/bin/env bash
# Reproduces the perception-coupling experiment of docs/RESULTS.md (the motion-
# library thesis, §3.4.4 and "Perceptual coupling") through the HTTP API with
# `apprentice-sim perceive`, against a server on a free port with a fresh
# temporary database: DEMOS `strokes` demonstrations, each with its 32 x 32
# image; a joint eigenforce library of LIBRARY_DIM components; one perception
# model per setting in PERCEPTION (default: fixed and trained features, each
# with a linear and an mlp head; split 90/5/5, batch 32, mlp 100 epochs as in
# the thesis); then for CONTEXTS held-out target images, INITS PoWER runs of
# TRIALS trials per start (the prediction, a random demonstration's point as in
# the thesis' PoWER protocol, the demonstrations' mean), σ = START_SCALE x the
# demonstrations' latent spread, counting the trials to TARGET_REWARD.
# Usage: scripts/perception_results.sh; CSVs go to OUT (default docs/sim).
# APPRENTICE_BIN / SIM_BIN select prebuilt binaries (default: build release).
set -euo pipefail
cd "$(dirname "$0")/.."
out="${OUT:-docs/sim}"
mkdir -p "$out"
if [ -z "${APPRENTICE_BIN:-}" ] || [ -z "${SIM_BIN:-}" ]; then
    cargo build --release --locked -q -p apprentice -p apprentice-sim
fi
export APPRENTICE_BIN="${APPRENTICE_BIN:-target/release/apprentice}"
sim="${SIM_BIN:-target/release/apprentice-sim}"
tmp="$(mktemp -d)"
source scripts/lib/server.sh
start_server "$tmp/perception.db" --durability normal

perception_flags=()
if [ -n "${PERCEPTION:-}" ]; then
    while IFS= read -r setting; do
        [ -n "$setting" ] && perception_flags+=(--perception "$setting")
    done <<<"$PERCEPTION"
fi
"$sim" perceive strokes --server "$url" --out "$out" \
    --demos "${DEMOS:-1000}" --library-dim "${LIBRARY_DIM:-10}" \
    --contexts "${CONTEXTS:-20}" --inits "${INITS:-2}" --trials "${TRIALS:-200}" \
    --target-reward "${TARGET_REWARD:-0.8}" --start-scale "${START_SCALE:-0.5}" \
    --seed "${SEED:-1}" "${perception_flags[@]}"
