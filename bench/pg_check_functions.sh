#!/usr/bin/env bash
# What a row's CHECK constraints cost PostgreSQL per insert, by how the check
# calls its helper: a SQL function (inlined, so its body is parsed for every
# statement; migrations/postgres/0001), a PL/pgSQL function (compiled once per
# session; migration 0003), the cast written into the check, and no check. Each
# table has four JSON checks and one finite-real check, like `trials`; pgbench
# runs transactions of 20 prepared inserts for PGBENCH_SECONDS (default 5) per
# table on a throwaway cluster (scripts/lib/postgres.sh). Prints pgbench's mean
# latency per transaction; (latency − no-check latency) / 20 is the checks'
# cost per insert.
set -euo pipefail

cd "$(dirname "$0")/.."
seconds=${PGBENCH_SECONDS:-5}
source scripts/lib/postgres.sh
scripts=$(mktemp -d)
trap 'stop_postgres; rm -rf "$scripts"' EXIT
start_postgres >/dev/null
bin=$(postgres_bin)
port=${postgres_url##*:}
port=${port%%/*}
"$bin/psql" -h 127.0.0.1 -p "$port" -U postgres -X -q <<'SQL'
CREATE FUNCTION json_sql(text) RETURNS boolean LANGUAGE sql IMMUTABLE STRICT PARALLEL SAFE
    AS $$ SELECT $1::json IS NOT NULL $$;
CREATE FUNCTION finite_sql(double precision) RETURNS boolean LANGUAGE sql IMMUTABLE STRICT PARALLEL SAFE
    AS $$ SELECT abs($1) <= 1.7976931348623157e308 $$;
CREATE FUNCTION json_plpgsql(text) RETURNS boolean LANGUAGE plpgsql IMMUTABLE STRICT PARALLEL SAFE
    AS $$ BEGIN RETURN $1::json IS NOT NULL; END $$;
CREATE FUNCTION finite_plpgsql(double precision) RETURNS boolean LANGUAGE plpgsql IMMUTABLE STRICT PARALLEL SAFE
    AS $$ BEGIN RETURN abs($1) <= 1.7976931348623157e308; END $$;
CREATE TABLE checks_sql (a text CHECK (json_sql(a)), b text CHECK (b IS NULL OR json_sql(b)),
    c text CHECK (json_sql(c)), d text CHECK (d IS NULL OR json_sql(d)),
    r float8 CHECK (r IS NULL OR finite_sql(r)));
CREATE TABLE checks_plpgsql (a text CHECK (json_plpgsql(a)), b text CHECK (b IS NULL OR json_plpgsql(b)),
    c text CHECK (json_plpgsql(c)), d text CHECK (d IS NULL OR json_plpgsql(d)),
    r float8 CHECK (r IS NULL OR finite_plpgsql(r)));
CREATE TABLE checks_inline (a text CHECK (a::json IS NOT NULL), b text CHECK (b IS NULL OR b::json IS NOT NULL),
    c text CHECK (c::json IS NOT NULL), d text CHECK (d IS NULL OR d::json IS NOT NULL),
    r float8 CHECK (r IS NULL OR abs(r) <= 1.7976931348623157e308));
CREATE TABLE checks_none (a text, b text, c text, d text, r float8);
SQL
for table in checks_sql checks_plpgsql checks_inline checks_none; do
    {
        echo "BEGIN;"
        for _ in $(seq 20); do
            echo "INSERT INTO $table VALUES ('[1.5,2.5,3.5]', NULL, '[0.1,0.2,0.3,0.4,0.5,0.6,0.7,0.8,0.9,1.0]', '{\"a\":1}', 0.5);"
        done
        echo "COMMIT;"
    } > "$scripts/$table.sql"
    latency=$("$bin/pgbench" -h 127.0.0.1 -p "$port" -U postgres -n -M prepared -T "$seconds" \
        -f "$scripts/$table.sql" postgres | sed -n 's/^latency average = //p')
    echo "$table: $latency per transaction of 20 inserts"
done
