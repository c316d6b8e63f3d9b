# Sourced by scripts/test.sh, .ci/run and the PostgreSQL benchmark:
# `start_postgres [SERVER OPTIONS...]` creates a throwaway PostgreSQL cluster in a
# temporary directory and starts it on a free port of 127.0.0.1, then sets
# $postgres_url (a superuser URL, no password: the cluster trusts local
# connections) and exports APPRENTICE_TEST_POSTGRES to it. `stop_postgres` stops
# the cluster and deletes its directory. Uses the newest installed
# /usr/lib/postgresql/*/bin (Debian's postgresql package); as root the server runs
# as the `postgres` user (PostgreSQL refuses to run as root).

postgres_bin() {
    local bin
    bin=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -1)
    [ -n "$bin" ] && [ -x "$bin/initdb" ] || return 1
    echo "$bin"
}

# Runs a PostgreSQL server command as the cluster's owner.
as_postgres() {
    if [ "$(id -u)" = 0 ]; then
        runuser -u postgres -- "$@"
    else
        "$@"
    fi
}

start_postgres() {
    local bin port
    bin=$(postgres_bin) || { echo "no PostgreSQL server (apt-get install postgresql)" >&2; return 1; }
    postgres_dir=$(mktemp -d /tmp/apprentice-pg.XXXXXX)
    chmod 755 "$postgres_dir"
    [ "$(id -u)" = 0 ] && chown postgres "$postgres_dir"
    port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
    as_postgres "$bin/initdb" -D "$postgres_dir/data" -U postgres --auth=trust -E UTF8 --no-locale >"$postgres_dir/initdb.log" 2>&1 \
        || { cat "$postgres_dir/initdb.log" >&2; return 1; }
    local options="-p $port -h 127.0.0.1 -k $postgres_dir -c max_connections=300"
    for option in "$@"; do options="$options $option"; done
    as_postgres "$bin/pg_ctl" -D "$postgres_dir/data" -l "$postgres_dir/server.log" -w -t 60 -o "$options" start >/dev/null \
        || { cat "$postgres_dir/server.log" >&2; return 1; }
    postgres_url="postgres://postgres@127.0.0.1:$port/postgres"
    export APPRENTICE_TEST_POSTGRES=$postgres_url
    echo "PostgreSQL $("$bin/postgres" --version | awk '{print $3}') on 127.0.0.1:$port ($postgres_dir)"
}

stop_postgres() {
    [ -n "${postgres_dir:-}" ] || return 0
    as_postgres "$(postgres_bin)/pg_ctl" -D "$postgres_dir/data" -m fast -w stop >/dev/null 2>&1 || true
    rm -rf "$postgres_dir"
    postgres_dir=
}
