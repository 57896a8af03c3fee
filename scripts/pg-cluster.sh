#!/usr/bin/env bash
# A throwaway PostgreSQL cluster for the tests: initdb in a temporary folder, pg_ctl on a
# free loopback port, trust authentication on loopback only, fsync on (the durability tests
# mean it). Nothing outside the folder is touched.
#
#   bash scripts/pg-cluster.sh start DIR   # prints the URL of the `postgres` database
#   bash scripts/pg-cluster.sh restart DIR # fast shutdown and start again, same port
#   bash scripts/pg-cluster.sh stop DIR
#
# PostgreSQL refuses to run as root: as root, the cluster runs as the `postgres` user
# (Debian's package makes it), as anyone else, as that user.
set -euo pipefail

cmd="${1:-}"
dir="${2:-}"
if [[ -z "$cmd" || -z "$dir" ]]; then
    echo "usage: $0 start|restart|stop DIR" >&2
    exit 2
fi

bin=""
for v in 17 16 15 14 13; do
    if [[ -x "/usr/lib/postgresql/$v/bin/pg_ctl" ]]; then
        bin="/usr/lib/postgresql/$v/bin"
        break
    fi
done
if [[ -z "$bin" ]]; then
    echo "PostgreSQL server binaries not found (apt-get install postgresql)" >&2
    exit 1
fi

as_owner() {
    if [[ "$(id -u)" == 0 ]]; then
        runuser -u postgres -- "$@"
    else
        "$@"
    fi
}

case "$cmd" in
start)
    mkdir -p "$dir"
    if [[ "$(id -u)" == 0 ]]; then
        chown postgres: "$dir"
        # The folder's parents must be traversable by the postgres user.
        p="$dir"
        while [[ "$p" != "/" ]]; do
            p="$(dirname "$p")"
            chmod o+x "$p" 2>/dev/null || true
        done
    fi
    port="$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')"
    as_owner "$bin/initdb" -D "$dir/data" -U postgres -A trust --no-instructions -E UTF8 >"$dir/initdb.log" 2>&1 \
        || { cat "$dir/initdb.log" >&2; exit 1; }
    # The settings a clinic's PostgreSQL gets (deploy/postgresql.conf): the benchmarks
    # measure what the docs recommend.
    here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
    cp "$here/deploy/postgresql.conf" "$dir/data/telearm.conf"
    if [[ "$(id -u)" == 0 ]]; then chown postgres: "$dir/data/telearm.conf"; fi
    echo "include 'telearm.conf'" >>"$dir/data/postgresql.conf"
    as_owner "$bin/pg_ctl" -D "$dir/data" -l "$dir/postgres.log" -w -t 60 \
        -o "-c listen_addresses=127.0.0.1 -c port=$port -c unix_socket_directories='$dir' -c max_connections=300 -c shared_buffers=128MB" \
        start >/dev/null || { cat "$dir/postgres.log" >&2; exit 1; }
    echo "$port" >"$dir/port"
    echo "postgres://postgres@127.0.0.1:$port/postgres"
    ;;
restart)
    as_owner "$bin/pg_ctl" -D "$dir/data" -l "$dir/postgres.log" -m fast -w -t 60 restart >/dev/null \
        || { cat "$dir/postgres.log" >&2; exit 1; }
    ;;
stop)
    if [[ -d "$dir/data" ]]; then
        as_owner "$bin/pg_ctl" -D "$dir/data" -m fast -w stop >/dev/null 2>&1 || true
    fi
    ;;
*)
    echo "usage: $0 start|restart|stop DIR" >&2
    exit 2
    ;;
esac
