#!/usr/bin/env bash
# PostgreSQL for the tests: a throwaway cluster (trust auth, loopback only) under
# $AEGIS_SERVICES_DIR/postgres, run by the `postgres` system user (it refuses to run as root).
#   infra/ci/postgres.sh install | start | stop | env
source "$(dirname "$0")/lib.sh"
PORT=${AEGIS_PG_PORT:-55432}
DATA=$AEGIS_SERVICES_DIR/postgres
PIDFILE=$AEGIS_SERVICES_DIR/postgres.pid
bindir() { ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n1; }
as_postgres() { if [[ $(id -u) == 0 ]]; then runuser -u postgres -- "$@"; else "$@"; fi; }
ready() { "$(bindir)/pg_isready" -h 127.0.0.1 -p "$PORT" -q; }

case ${1:-} in
  install) apt_install postgresql ;;
  start)
    if ready; then log "postgres already up on $PORT"; exit 0; fi
    BIN=$(bindir)
    [[ -n $BIN ]] || { log "no PostgreSQL binaries: infra/ci/postgres.sh install"; exit 1; }
    if [[ ! -f $DATA/PG_VERSION ]]; then
      mkdir -p "$DATA"
      # the postgres user must reach its data directory through a root-owned (mktemp: 700) parent
      [[ $(id -u) == 0 ]] && chmod o+x "$AEGIS_SERVICES_DIR"
      [[ $(id -u) == 0 ]] && chown postgres: "$DATA"
      as_postgres "$BIN/initdb" -D "$DATA" --auth=trust -U postgres >/dev/null
    fi
    # the socket goes in the data directory: /var/run/postgresql may not exist outside the package's service
    as_postgres "$BIN/pg_ctl" -D "$DATA" -l "$DATA/server.log" -w \
      -o "-c listen_addresses=127.0.0.1 -p $PORT -k $DATA" start >/dev/null
    head -n1 "$DATA/postmaster.pid" > "$PIDFILE"
    wait_for 30 "postgres on $PORT" ready
    log "postgres up on 127.0.0.1:$PORT (pid $(cat "$PIDFILE"))" ;;
  stop)
    # SIGINT is PostgreSQL's fast shutdown
    stop_pidfile "$PIDFILE" INT
    log "postgres stopped" ;;
  env) echo "export AEGIS_TEST_POSTGRES=postgresql://postgres@127.0.0.1:$PORT/postgres" ;;
  *) echo "usage: $0 install|start|stop|env" >&2; exit 2 ;;
esac
