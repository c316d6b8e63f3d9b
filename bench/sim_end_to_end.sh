#!/usr/bin/env bash
# End-to-end episodes per second through the server: for every task model, a
# `random` run worked by `apprentice-sim work` with 1 and with 8 episodes in
# flight (ask over HTTP with the server-decoded trajectory, simulate, tell), on a
# release server with default durability (every commit fsynced). Prints a table.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --locked -q -p apprentice -p apprentice-sim
sim=target/release/apprentice-sim
tmp="$(mktemp -d)"
source scripts/lib/server.sh
start_server "$tmp/bench.db"

echo "| task | episodes | 1 in flight (episodes/s) | 8 in flight (episodes/s) | simulation alone, 1 core (episodes/s) |"
echo "|---|---:|---:|---:|---:|"
for spec in sphere:15x1:3000 rosenbrock:15x1:3000 reaching:400 feeding:2000 shoe:2000 tetherball:300; do
    task="${spec%:*}" episodes="${spec##*:}"
    id="$("$sim" setup "$task" --server "$url" --demos 4)"
    rates=()
    for k in 1 8; do
        run="$(curl -s -X POST "$url/v1/tasks/$id/runs" -H 'content-type: application/json' \
            -d '{"optimizer": {"kind": "random"}, "seed": 1}' | sed -n 's/^{"id":\([0-9]*\).*/\1/p')"
        line="$("$sim" work --server "$url" --run "$run" --episodes "$episodes" \
            --concurrency "$k" --quiet | grep 'episodes told')"
        rates+=("$(sed -n 's/.*(\([0-9.]*\)\/s).*/\1/p' <<<"$line")")
    done
    alone="$("$sim" bench "$task" --seconds 1 | tail -1 | cut -d'|' -f4 | tr -d ' ')"
    echo "| $task | $episodes | ${rates[0]} | ${rates[1]} | $alone |"
done
