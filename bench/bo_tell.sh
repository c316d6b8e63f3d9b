#!/usr/bin/env bash
# bo-ucb tell latency at N = 500 observations while refits run (benches/bo_tell.rs)
# against the release server. The client runs in the test profile (`cargo test
# --bench`), which reuses the test build; the server is the release binary.
# BENCH_DEMOS, BENCH_OBSERVATIONS and BENCH_CLIENTS (defaults 450, 500, 4) set the
# size; BENCH_JSON names a file for the results.
set -euo pipefail

cd "$(dirname "$0")/.."
cargo build --release --bin apprentice
APPRENTICE_BIN="$PWD/target/release/apprentice" cargo test --bench bo_tell
