#!/usr/bin/env bash
# The tests' own PostgreSQL cluster: Debian's postgresql (installed when missing), a cluster in a
# folder of its own (not the system's 'main'), listening on 127.0.0.1 only, on a free port.
#
#   scripts/test-postgres.sh start    start it if it is not running; print its SQLAlchemy URL
#   scripts/test-postgres.sh status   exit 0 if it is running
#   scripts/test-postgres.sh stop     stop it (its data stay, so the next start is quick)
#
# The folder is STALKBOT_TEST_PG_DIR, or one per user and checkout under TMPDIR (/tmp). Its
# superuser 'stalkbot' has a random password (kept in the folder, mode 600) and owns the
# database 'stalkbot_test'; the tests create and drop databases of their own beside it. Being a
# throw-away test cluster it runs with fsync off. As root the server runs as the 'postgres' user
# the package creates (PostgreSQL refuses to run as root). Safe to run again: a running cluster
# is reused, a stopped one restarted, a half-made one made again.
set -euo pipefail
cd "$(dirname "$0")/.."

checkout=$(pwd)
base=${STALKBOT_TEST_PG_DIR:-${TMPDIR:-/tmp}/stalkbot-pg-$(id -u)-$(printf %s "$checkout" | sha256sum | cut -c1-8)}
data=$base/data
say() { echo "test-postgres: $*" >&2; }

find_bin() {
    local initdb
    initdb=$(ls -d /usr/lib/postgresql/*/bin/initdb 2>/dev/null | sort -V | tail -n 1)
    [ -n "$initdb" ] && dirname "$initdb"
}

bin=$(find_bin || true)

install() {
    if [ "$(id -u)" -eq 0 ]; then
        say "installing Debian's postgresql"
        apt-get update -qq
        # policy-rc.d may forbid starting the system cluster (containers): that is fine, the
        # tests use a cluster of their own.
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >/dev/null
        bin=$(find_bin || true)
    fi
    if [ -z "$bin" ]; then
        say "PostgreSQL is not installed; run this, then run the tests again:"
        say "    sudo apt-get install -y postgresql"
        exit 1
    fi
}

as_owner() {
    if [ "$(id -u)" -eq 0 ]; then
        runuser -u postgres -- "$@"
    else
        "$@"
    fi
}

running() { [ -n "$bin" ] && [ -f "$data/postmaster.pid" ] && as_owner "$bin/pg_ctl" -D "$data" status >/dev/null 2>&1; }

free_port() {
    # The kernel's choice of a free port (python3: the machine's, not the virtual environment's).
    python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

init() {
    say "creating a cluster in $data"
    rm -rf "$base"
    mkdir -p "$base"
    chmod 700 "$base"
    if [ "$(id -u)" -eq 0 ]; then chown postgres: "$base"; fi
    local pw
    pw=$(python3 -c 'import secrets; print(secrets.token_hex(16))')
    as_owner bash -c "umask 077 && printf %s '$pw' > '$base/password'"
    as_owner "$bin/initdb" -D "$data" -U stalkbot --pwfile="$base/password" -E UTF8 \
        --auth-local=trust --auth-host=scram-sha-256 --no-instructions >"$base/initdb.log"
    as_owner bash -c "cat >> '$data/postgresql.conf'" <<EOF

# stalkbot tests: loopback only, sockets in the data folder, durability traded for speed.
listen_addresses = '127.0.0.1'
unix_socket_directories = '$data'
max_connections = 200
fsync = off
synchronous_commit = off
full_page_writes = off
EOF
}

start() {
    [ -n "$bin" ] || install
    if ! [ -s "$data/PG_VERSION" ] || ! [ -s "$base/password" ]; then
        init
    fi
    if ! running; then
        local port
        port=$(free_port)
        as_owner "$bin/pg_ctl" -D "$data" -l "$base/server.log" -w -t 60 -o "-p $port" start \
            >/dev/null || { say "the server did not start; its log:"; tail -n 20 "$base/server.log" >&2; exit 1; }
    fi
    # postmaster.pid: line 4 is the port
    local port pw url
    port=$(sed -n 4p "$data/postmaster.pid")
    pw=$(cat "$base/password")
    export PGPASSWORD=$pw
    if [ -z "$("$bin/psql" -h 127.0.0.1 -p "$port" -U stalkbot -d postgres -tAc \
        "SELECT 1 FROM pg_database WHERE datname = 'stalkbot_test'")" ]; then
        "$bin/createdb" -h 127.0.0.1 -p "$port" -U stalkbot stalkbot_test
    fi
    echo "postgresql+psycopg://stalkbot:$pw@127.0.0.1:$port/stalkbot_test"
}

case "${1:-}" in
    start) start ;;
    status) running ;;
    stop)
        if running; then as_owner "$bin/pg_ctl" -D "$data" -m fast -w stop >/dev/null; fi
        ;;
    *)
        echo "usage: $0 start|status|stop" >&2
        exit 2
        ;;
esac
