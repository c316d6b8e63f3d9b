#!/usr/bin/env bash
# bo-ucb tell latency at N = 500 observations while refits run (benches/bo_tell.rs),
# against the release server. BENCH_DEMOS, BENCH_OBSERVATIONS and BENCH_CLIENTS
# (defaults 450, 500, 4) set the size; BENCH_JSON a file for the results.
set -euo pipefail

cd "$(dirname "$0")/.."
cargo build --release --bin apprentice
APPRENTICE_BIN=target/release/apprentice cargo bench --bench bo_tell
