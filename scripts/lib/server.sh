# Sourced by the benchmark and experiment scripts: `start_server DB [FLAGS...]`
# starts $APPRENTICE_BIN (default target/release/apprentice) on a free port with
# the database file DB,
# sets $server (its pid) and $url; when the script exits it stops the server and
# removes the script's $tmp directory, if it set one.
start_server() {
    local db=$1
    shift
    server_log="$(mktemp)"
    "${APPRENTICE_BIN:-target/release/apprentice}" serve --bind 127.0.0.1:0 --db "$db" "$@" >"$server_log" 2>&1 &
    server=$!
    trap 'kill $server 2>/dev/null; wait $server 2>/dev/null; rm -rf "$server_log" ${tmp:+"$tmp"}' EXIT
    for _ in $(seq 100); do
        grep -q "listening on" "$server_log" && break
        sleep 0.1
    done
    url="$(sed -n 's/.*listening on \(http:[^ ]*\).*/\1/p' "$server_log" | head -1)"
    [ -n "$url" ] || { cat "$server_log" >&2; return 1; }
}
