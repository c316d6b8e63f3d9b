#!/usr/bin/env bash
# The whole test suite (the README's test command): the Rust unit and black-box
# tests, the Python client's pytest suite against the real server binary,
# schemathesis against the served OpenAPI document, and the dashboard in
# Chromium (needs Debian's chromium package). The Python parts create their own
# venvs (clients/python/.venv, .venv-fuzz, .venv-browser) on first use.
set -euo pipefail
cd "$(dirname "$0")/.."

# The PostgreSQL backend's tests (the store contract suite and tests/postgres.rs)
# run against $APPRENTICE_TEST_POSTGRES; without one, a throwaway cluster is
# started here when a PostgreSQL server is installed (scripts/lib/postgres.sh),
# and the tests say they skip otherwise.
source scripts/lib/postgres.sh
if [ -z "${APPRENTICE_TEST_POSTGRES:-}" ] && postgres_bin >/dev/null; then
    echo "== PostgreSQL (throwaway cluster for the tests)"
    start_postgres
    trap stop_postgres EXIT
fi

echo "== Rust tests (cargo test --workspace)"
log=$(mktemp)
cargo test --workspace --locked 2>&1 | tee "$log"
# One closing line over every test binary (cargo's own last line is the doc-tests').
awk '/^test result:/ { for (i = 1; i <= NF; i++) { if ($(i+1) ~ /^passed/) p += $i; if ($(i+1) ~ /^failed/) f += $i } }
     END { printf "rust tests: %d passed, %d failed\n", p, f }' "$log"
rm -f "$log"

echo "== Python client tests (clients/python, against target/debug/apprentice)"
APPRENTICE_BIN="$PWD/target/debug/apprentice" bash clients/python/run_tests.sh -q

echo "== API fuzzing (schemathesis against /openapi.json)"
bash scripts/fuzz_api.sh

echo "== Dashboard in Chromium (tests/browser, playwright)"
bash scripts/browser_test.sh
