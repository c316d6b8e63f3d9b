#!/usr/bin/env bash
# Dashboard page latency at 100,000 trials (bench/ui_pages.py) against the real
# server on a fresh database; the peer is the JSON API's run summary and trial
# page, timed the same way. APPRENTICE_BIN names a server binary (default: the
# debug build, which is built here); UI_BENCH_TRIALS, UI_BENCH_CLIENTS and
# UI_BENCH_REPS as in bench/ui_pages.py. Needs only python3.
set -euo pipefail
cd "$(dirname "$0")/.."

bin=${APPRENTICE_BIN:-}
if [ -z "$bin" ]; then
    cargo build --locked --bin apprentice
    bin=target/debug/apprentice
fi
dir=$(mktemp -d)
trap 'kill "$pid" 2>/dev/null || true; wait "$pid" 2>/dev/null || true; rm -rf "$dir"' EXIT
"$bin" serve --bind 127.0.0.1:0 --db "$dir/bench.db" >"$dir/out" 2>"$dir/server.log" &
pid=$!
for _ in $(seq 600); do
    grep -q "listening on" "$dir/out" && break
    sleep 0.05 # polls the listening line
done
base=$(sed -n 's/^apprentice listening on //p' "$dir/out")
[ -n "$base" ] || { cat "$dir/server.log"; exit 1; }
echo "server $bin at $base"
python3 bench/ui_pages.py "$base"
