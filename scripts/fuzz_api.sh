#!/usr/bin/env bash
# Fuzzes the HTTP API with schemathesis against the server's own /openapi.json:
# builds the server, starts it on a free port with a temporary database and a
# little data (a task, a run, a trial, so that small ids exist), and runs every
# check over every operation. Fails on any 5xx, any response that violates the
# document, and any schema-violating request the server accepts.
#
#   scripts/fuzz_api.sh                   # debug build, the CI settings
#   FUZZ_PROFILE=release FUZZ_MAX_EXAMPLES=200 FUZZ_SEED=7 scripts/fuzz_api.sh
#
# positive_data_acceptance is left out: the document cannot express the rules that
# depend on stored data or on other fields (a context has the task's dimension, a
# promp/dmp task needs a trajectory, latent_dim must be below the number of
# demonstrations, optimizer.kind inside a free-form object), so schema-valid
# requests that break them are rightly refused with 422.
#
# schemathesis is installed from PyPI into .venv-fuzz/ (gitignored) at the
# pinned version. The run is seeded and derandomized, so CI sees the same
# requests every time.
set -euo pipefail
cd "$(dirname "$0")/.."

profile=${FUZZ_PROFILE:-debug}
max_examples=${FUZZ_MAX_EXAMPLES:-60}
seed=${FUZZ_SEED:-20261213}
min_requests=${FUZZ_MIN_REQUESTS:-1000}
version=4.32.5
venv=.venv-fuzz

echo "== fuzz: build ($profile)"
if [ "$profile" = release ]; then
    cargo build --release --locked --bin apprentice
else
    # The same build as `cargo test` (dev-dependency features unified), so
    # after the tests in .ci/run nothing is rebuilt.
    cargo build --locked --workspace --tests
fi
bin=target/$profile/apprentice

if ! "$venv/bin/schemathesis" --version 2>/dev/null | grep -q "version $version\$"; then
    echo "== fuzz: installing schemathesis $version into $venv"
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet --disable-pip-version-check "schemathesis==$version"
fi

work=$(mktemp -d)
pid=
cleanup() {
    if [ -n "$pid" ]; then kill "$pid" 2>/dev/null || true; wait "$pid" 2>/dev/null || true; fi
    rm -rf "$work"
}
trap cleanup EXIT

# With a token, so that the bearer requirement the document declares is real
# (schemathesis checks that requests without it or with a bad one are refused).
"$bin" migrate --db "$work/fuzz.db" >/dev/null 2>&1
token=$("$bin" token create --role admin --name fuzz --db "$work/fuzz.db" 2>/dev/null | grep -o 'apt_[A-Za-z0-9_-]*' | head -1)
[ -n "$token" ] || { echo "could not create a token" >&2; exit 1; }

"$bin" serve --bind 127.0.0.1:0 --db "$work/fuzz.db" --reaper-interval-ms 200 \
    >"$work/stdout" 2>"$work/server.log" &
pid=$!
base=
for _ in $(seq 1 200); do
    base=$(sed -n 's/^apprentice listening on //p' "$work/stdout")
    [ -n "$base" ] && break
    kill -0 "$pid" 2>/dev/null || { cat "$work/server.log"; echo "server exited" >&2; exit 1; }
    sleep 0.05
done
[ -n "$base" ] || { echo "server did not start" >&2; exit 1; }
echo "== fuzz: server at $base"

post() {
    curl -sf -X POST "$base$1" -H 'content-type: application/json' \
        -H "authorization: Bearer $token" -d "$2" >/dev/null
}
post /v1/tasks '{"name": "sphere", "context": [{"name": "s", "lower": 0, "upper": 1}],
    "encoding": {"kind": "raw", "dim": 2}, "bounds": {"lower": [-1, -1], "upper": [1, 1]}}'
post /v1/tasks/1/demonstrations '{"demonstrations": [{"context": [0.5], "weights": [0.1, 0.2]}]}'
post /v1/tasks/1/runs '{"optimizer": {"kind": "random"}, "seed": 1}'
post /v1/runs/1/ask '{"context": [0.5], "worker": "fuzz"}'

echo "== fuzz: schemathesis $version, seed $seed, up to $max_examples examples per operation"
status=0
schemathesis=$PWD/$venv/bin/schemathesis
# From the temp dir, so that schemathesis' own .schemathesis/ cache lands there.
(cd "$work" && "$schemathesis" run "$base/openapi.json" \
    --checks all \
    --exclude-checks positive_data_acceptance \
    --header "Authorization: Bearer $token" \
    --max-examples "$max_examples" \
    --seed "$seed" \
    --generation-deterministic \
    --workers 1 \
    --request-timeout 10 \
    --suppress-health-check all \
    --no-color) || status=$?

metrics=$(curl -sf "$base/metrics")
requests=$(awk '/^apprentice_http_requests_total/ { n += $NF } END { print n + 0 }' <<<"$metrics")
server_errors=$(awk '/^apprentice_http_requests_total.*status="5/ { n += $NF } END { print n + 0 }' <<<"$metrics")
echo "== fuzz: the server answered $requests requests, $server_errors with 5xx"
grep '^apprentice_http_requests_total' <<<"$metrics" | awk '{ split($1, a, "status=\""); s[substr(a[2], 1, 3)] += $NF }
    END { for (k in s) printf "   status %s: %d\n", k, s[k] }' | sort
if [ "$server_errors" -ne 0 ] || grep -q 'panicked' "$work/server.log"; then
    grep '^apprentice_http_requests_total.*status="5' <<<"$metrics" >&2 || true
    grep -m 20 'panicked\|ERROR' "$work/server.log" >&2 || true
    echo "the server answered with 5xx or panicked" >&2
    exit 1
fi
if [ "$status" -ne 0 ]; then
    echo "schemathesis found problems (exit $status)" >&2
    exit "$status"
fi
if [ "$requests" -lt "$min_requests" ]; then
    echo "only $requests requests, expected at least $min_requests" >&2
    exit 1
fi
echo "== fuzz: passed"
