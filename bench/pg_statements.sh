#!/usr/bin/env bash
# Where PostgreSQL's time goes in the ask+tell loop: one release server on a
# throwaway PostgreSQL cluster with pg_stat_statements (and, with EXPLAIN=1,
# auto_explain logging the plan of every statement), 8 Python clients
# (bench/python_roundtrip.py) for BENCH_SECONDS (default 5) per optimiser
# (OPTIMIZERS, default "random,ccmaes"); then every statement of the benchmark's
# database with its calls per told trial and mean time, and with EXPLAIN=1 how
# often each plan node read which index of `trials`. Mean times are wall clock
# inside the executor, so they include waiting for a core on a loaded machine;
# read calls per trial as exact, times as relative. pg_stat_statements costs
# little, auto_explain a lot: the throughput of an EXPLAIN=1 run is not the
# server's.
#
# APPRENTICE_BIN a server binary (default: cargo build --release); BENCH_VENV as
# in bench/postgres.sh.
set -euo pipefail

cd "$(dirname "$0")/.."
export BENCH_SECONDS="${BENCH_SECONDS:-5}"
optimizers=${OPTIMIZERS:-random,ccmaes}
venv=${BENCH_VENV:-/tmp/apprentice-bench-venv}

source scripts/lib/postgres.sh
source scripts/lib/venv.sh
trap stop_postgres EXIT

ensure_venv "$venv" optuna cmaes psycopg2-binary
if [[ -z "${APPRENTICE_BIN:-}" ]]; then
    cargo build --release --locked --bin apprentice
    export APPRENTICE_BIN="$PWD/target/release/apprentice"
fi
libraries=pg_stat_statements
explain=()
if [[ ${EXPLAIN:-0} == 1 ]]; then
    libraries=pg_stat_statements,auto_explain
    explain=(-c auto_explain.log_min_duration=0 -c auto_explain.log_analyze=on -c auto_explain.log_timing=off)
fi
start_postgres -c shared_preload_libraries=$libraries "${explain[@]}"
bin=$(postgres_bin)
port=${postgres_url##*:}
port=${port%%/*}
psql() { "$bin/psql" -h 127.0.0.1 -p "$port" -U postgres -X -q "$@"; }
psql -c "CREATE EXTENSION pg_stat_statements" -c "CREATE DATABASE bench"
export BENCH_DB_PID=$(head -1 "$postgres_dir/data/postmaster.pid")
BENCH_OPTIMIZERS=$optimizers BENCH_LEVELS=8 BENCH_INSTANCES=1 BENCH_DB="${postgres_url%/*}/bench" \
    "$venv/bin/python" bench/python_roundtrip.py

told=$(psql -d bench -At -c "SELECT count(*) FROM trials WHERE state = 'completed'")
echo
echo "Statements of the benchmark's database, $told told trials (all optimisers):"
psql -c "SELECT round(calls::numeric / $told, 2) AS calls_per_trial,
                round((total_exec_time / calls * 1000)::numeric, 1) AS mean_us,
                left(regexp_replace(query, '\s+', ' ', 'g'), 100) AS statement
         FROM pg_stat_statements
         WHERE dbid = (SELECT oid FROM pg_database WHERE datname = 'bench') AND calls >= $told / 10
         ORDER BY calls DESC, statement"
if [[ ${EXPLAIN:-0} == 1 ]]; then
    echo "Plan nodes on trials, by index (auto_explain):"
    grep -oE '(Index|Index Only|Seq) Scan( Backward)?( using [a-z_]+)? on trials' "$postgres_dir/server.log" |
        sort | uniq -c | sort -rn
fi
