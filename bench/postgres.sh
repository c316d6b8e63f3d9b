#!/usr/bin/env bash
# Apprentice on PostgreSQL with 1, 2 and 3 server instances beside Apprentice on
# SQLite and beside Optuna's RDB storage on the same PostgreSQL server, in one
# script, with the ratios; then the database's own commit rate with one shared
# advisory lock (the pattern of an exclusive write, and of every write of one
# lane) and without it (writes of runs in different lanes).
#
# Starts a throwaway PostgreSQL cluster (scripts/lib/postgres.sh, default
# settings: synchronous_commit on, like `--durability full`). Apprentice: the
# release server, K Python client processes (bench/python_roundtrip.py) spread
# round robin over the instances, a fresh database per instance count; then the
# same with the Rust benchmark client (benches/http_roundtrip.rs; RUST_CLIENT=0
# skips it).
# Optuna (bench/optuna_postgres.py): RandomSampler and CmaEsSampler, K threads
# sharing a study and K processes each loading it. The commit rate: pgbench from
# PostgreSQL's bin directory, one transaction = pg_advisory_xact_lock + one small
# INSERT, at 1 and 8 connections, and the same without the lock.
#
# Then the Python clients again with MANY_RUNS (default 8; 0 skips it) runs per
# optimiser, client i on run i mod MANY_RUNS, at 8 clients: the writes of runs in
# different lanes run at the same time (src/store/postgres). Optuna's rows are
# one study, so these rows get no ratio.
#
# BENCH_SECONDS (default 5) per level, LEVELS (default "8,32") client counts,
# INSTANCES (default "1 2 3"), PGBENCH_SECONDS (default 10), BENCH_VENV (default
# /tmp/apprentice-bench-venv; made on first use, deleted by nobody but you),
# APPRENTICE_BIN an existing server binary (skips the build).
set -euo pipefail

cd "$(dirname "$0")/.."
export BENCH_SECONDS="${BENCH_SECONDS:-5}"
levels=${LEVELS:-8,32}
instances=${INSTANCES:-1 2 3}
many_runs=${MANY_RUNS:-8}
pgbench_seconds=${PGBENCH_SECONDS:-10}
venv=${BENCH_VENV:-/tmp/apprentice-bench-venv}
out=$(mktemp -d)

source scripts/lib/postgres.sh
source scripts/lib/venv.sh
trap 'stop_postgres; rm -rf "$out"' EXIT

ensure_venv "$venv" optuna cmaes psycopg2-binary
if [[ -z "${APPRENTICE_BIN:-}" ]]; then
    cargo build --release --locked --bin apprentice
    export APPRENTICE_BIN="$PWD/target/release/apprentice"
fi
rust_client=${RUST_CLIENT:-1}
if [[ $rust_client == 1 ]]; then
    rust_bench=$(cargo bench --locked --bench http_roundtrip --no-run 2>&1 |
        sed -n 's/.*Executable .*(\(.*\))$/\1/p')
    [[ -x $rust_bench ]] || { echo "no http_roundtrip bench executable" >&2; exit 1; }
fi
start_postgres
bin=$(postgres_bin)
port=${postgres_url##*:}
port=${port%%/*}
export BENCH_DB_PID=$(head -1 "$postgres_dir/data/postmaster.pid")
pg() { "$bin/$1" -h 127.0.0.1 -p "$port" -U postgres "${@:2}"; }
load() { cut -d' ' -f1-3 /proc/loadavg; }
echo "load average at the start: $(load) ($(nproc) cores)"

echo "== Apprentice on SQLite =="
BENCH_LEVELS=$levels "$venv/bin/python" bench/python_roundtrip.py "$out/apprentice_sqlite.json"
for n in $instances; do
    echo "== Apprentice, $n instance(s) on PostgreSQL =="
    pg createdb "apprentice_$n"
    BENCH_DB="${postgres_url%/*}/apprentice_$n" BENCH_INSTANCES=$n BENCH_LEVELS=$levels \
        "$venv/bin/python" bench/python_roundtrip.py "$out/apprentice_pg$n.json"
done
if [[ $many_runs != 0 ]]; then
    for n in $instances; do
        echo "== Apprentice, $n instance(s) on PostgreSQL, $many_runs runs per optimiser =="
        pg createdb "apprentice_runs_$n"
        BENCH_DB="${postgres_url%/*}/apprentice_runs_$n" BENCH_INSTANCES=$n BENCH_LEVELS=8 \
            BENCH_RUNS=$many_runs "$venv/bin/python" bench/python_roundtrip.py "$out/apprentice_pg${n}_runs.json"
    done
fi
if [[ $rust_client == 1 ]]; then
    echo "== Apprentice on SQLite, Rust client =="
    BENCH_LEVELS=$levels BENCH_JSON="$out/rust_sqlite.json" "$rust_bench"
    for n in $instances; do
        echo "== Apprentice, $n instance(s) on PostgreSQL, Rust client =="
        pg createdb "apprentice_rust_$n"
        BENCH_DB="${postgres_url%/*}/apprentice_rust_$n" BENCH_INSTANCES=$n BENCH_LEVELS=$levels \
            BENCH_JSON="$out/rust_pg$n.json" "$rust_bench"
    done
fi
echo "== Optuna on PostgreSQL =="
BENCH_LEVELS=$levels PYTHONPATH=bench "$venv/bin/python" bench/optuna_postgres.py "$postgres_url" "$out/optuna.json"

echo "== PostgreSQL commit rate (pgbench, ${pgbench_seconds} s per row) =="
pg createdb commits
"$venv/bin/python" -c 'import psycopg2, sys; c = psycopg2.connect(sys.argv[1]); c.autocommit = True
c.cursor().execute("CREATE TABLE commits (id bigserial PRIMARY KEY, v bigint NOT NULL)")' "${postgres_url%/*}/commits"
lock=$(sed -n 's/^pub const WRITE_LOCK: i64 = \(0x[0-9a-f_]*\);.*/\1/p' src/store/postgres/mod.rs | tr -d _)
printf 'BEGIN;\nSELECT pg_advisory_xact_lock(%d);\nINSERT INTO commits (v) VALUES (1);\nCOMMIT;\n' "$lock" >"$out/locked.sql"
printf 'BEGIN;\nINSERT INTO commits (v) VALUES (1);\nCOMMIT;\n' >"$out/unlocked.sql"
for script in locked unlocked; do
    for c in 1 8; do
        tps=$(pg pgbench -n -M prepared -f "$out/$script.sql" -c "$c" -j "$c" -T "$pgbench_seconds" commits 2>&1 |
            sed -n 's/^tps = \([0-9.]*\).*/\1/p')
        echo "{\"script\": \"$script\", \"connections\": $c, \"tps\": ${tps:-0}}" >>"$out/pgbench.jsonl"
        echo "$script, $c connection(s): $tps commits/s"
    done
done

echo
echo "== Combined (load average at the end: $(load)) =="
"$venv/bin/python" - "$out" "$instances" <<'PY'
import json, os, sys

out, instances = sys.argv[1], sys.argv[2].split()
peer = {"random": "random", "ccmaes": "cmaes"}  # our optimizer -> Optuna sampler
def load(name):
    path = os.path.join(out, name)
    return json.load(open(path))["results"] if os.path.exists(path) else []


optuna = {(r["sampler"], r["mode"], r["workers"]): r["trials_per_s"] for r in load("optuna.json")}
rows = []
for client in ("python", "rust"):
    prefix = "apprentice" if client == "python" else "rust"
    rows += [(client, "SQLite", r) for r in load(f"{prefix}_sqlite.json")]
    rows += [(client, "PostgreSQL", r) for n in instances for r in load(f"{prefix}_pg{n}.json")]
    rows += [(client, "PostgreSQL", r) for n in instances for r in load(f"{prefix}_pg{n}_runs.json")]
rate = lambda r: "n/a" if r is None else f"{r:.1f}" if r else f"< {1 / seconds:.1f}"
rows.sort(key=lambda x: (x[0], x[2]["optimizer"], x[2]["clients"], x[2].get("runs", 1), x[1] == "PostgreSQL",
                         x[2].get("instances", 1)))
seconds = float(os.environ["BENCH_SECONDS"])
# No Optuna trial told in the window: its rate is below one per window.
ratio = lambda a, b: "n/a" if b is None else f"{a / b:.0f}×" if b else f"> {a * seconds:.0f}×"
print("| client | store | instances | optimizer / Optuna sampler | runs | clients | trials/s | ask p50 / p99 ms | errors "
      "| server CPU ms/trial | database CPU ms/trial | Optuna PG threads trials/s | Optuna PG processes trials/s "
      "| ratio vs threads | ratio vs processes |")
print("|---|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
for client, store, r in rows:
    s, k, a = peer.get(r["optimizer"], r["optimizer"]), r["clients"], r["trials_per_s"]
    runs = r.get("runs", 1)
    # Optuna's rows are one study: a ratio only for one run.
    t, p = (optuna.get((s, "threads", k)), optuna.get((s, "processes", k))) if runs == 1 else (None, None)
    # The Rust client reports CPU %; per trial that is % / 100 * 1000 ms / rate.
    server_ms = r.get("server_cpu_ms_per_trial", 10 * r["server_cpu_percent"] / max(a, 1e-9))
    db_ms = f"{r['db_cpu_ms_per_trial']:.2f}" if "db_cpu_ms_per_trial" in r and store == "PostgreSQL" else "–"
    print(f"| {client} | {store} | {r.get('instances', 1)} | {r['optimizer']} / {s} | {runs} | {k} | {a:.0f} "
          f"| {r['ask_p50_ms']:.1f} / {r['ask_p99_ms']:.1f} | {r['errors']} | {server_ms:.2f} "
          f"| {db_ms} | {rate(t)} | {rate(p)} | {ratio(a, t)} | {ratio(a, p)} |")
print()
for line in open(os.path.join(out, "pgbench.jsonl")):
    r = json.loads(line)
    print(f"pgbench {r['script']}: {r['connections']} connection(s), {r['tps']:.0f} commits/s "
          f"= {r['tps'] / 2:.0f} ask+tell trials/s at two write transactions per trial")
PY
