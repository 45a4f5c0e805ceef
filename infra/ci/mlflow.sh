#!/usr/bin/env bash
# An MLflow tracking server for the tests: the project's own `mlflow server` on the `mlflow`
# database of infra/ci/postgres.sh's cluster, proxying artifacts into $AEGIS_SERVICES_DIR/mlflow.
#   infra/ci/mlflow.sh install | start | stop | env
# The server is the leader of its own process group (uvicorn's supervisor and workers and
# MLflow's job runner are its children); stop ends the whole group and checks the port is free.
source "$(dirname "$0")/lib.sh"
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
PORT=${AEGIS_MLFLOW_PORT:-55000}
PG_PORT=${AEGIS_PG_PORT:-55432}
STATE=$AEGIS_SERVICES_DIR/mlflow
PIDFILE=$AEGIS_SERVICES_DIR/mlflow.pid
URL=http://127.0.0.1:$PORT
# psycopg2 named explicitly: SQLAlchemy 2.x maps a bare postgresql:// to whichever driver it prefers
BACKEND=postgresql+psycopg2://postgres@127.0.0.1:$PG_PORT/mlflow
START_LIMIT=180   # seconds; a first start (schema creation on PostgreSQL) took 20-40 s on 2 cores
WORKERS=2         # uvicorn workers: the tests' clients are a launcher or two

mlflow_bin() {
  if [[ -x $ROOT/.venv/bin/mlflow ]]; then echo "$ROOT/.venv/bin/mlflow"; else command -v mlflow; fi
}
healthy() { curl -fsS --max-time 2 "$URL/health" >/dev/null 2>&1; }
listening() { (exec 3<>"/dev/tcp/127.0.0.1/$PORT") 2>/dev/null; }
running() { [[ -f $PIDFILE ]] && kill -0 "$(head -n1 "$PIDFILE")" 2>/dev/null; }
settled() { healthy || ! running; }   # up, or dead: either way waiting longer is pointless
psql_pg() { psql -h 127.0.0.1 -p "$PG_PORT" -U postgres -d postgres -v ON_ERROR_STOP=1 -tAq "$@"; }

# stop_group: TERM to the server's process group, KILL to what is left after 15 s.
stop_group() {
  local pid i
  [[ -f $PIDFILE ]] || return 0
  pid=$(head -n1 "$PIDFILE")
  if [[ -n $pid ]] && kill -0 -- "-$pid" 2>/dev/null; then
    kill -TERM -- "-$pid" 2>/dev/null || true
    for ((i = 0; i < 30; i++)); do kill -0 -- "-$pid" 2>/dev/null || break; sleep 0.5; done
    kill -KILL -- "-$pid" 2>/dev/null || true
  fi
  rm -f "$PIDFILE"
}

case ${1:-} in
  install)
    BIN=$(mlflow_bin) || true
    [[ -n $BIN ]] || { log "no mlflow binary: pip install -e . in $ROOT/.venv"; exit 1; }
    log "mlflow: $BIN ($("$BIN" --version))" ;;
  start)
    if healthy; then log "mlflow already up on $URL"; exit 0; fi
    if listening; then log "port $PORT is taken by something that is not an MLflow server"; exit 1; fi
    BIN=$(mlflow_bin) || { log "no mlflow binary: infra/ci/mlflow.sh install"; exit 1; }
    "$(dirname "$BIN")/python" -c "import psycopg2" 2>/dev/null \
      || { log "mlflow's Python has no psycopg2: pip install -e '.[postgres]'"; exit 1; }
    pg_isready -h 127.0.0.1 -p "$PG_PORT" -q \
      || { log "no PostgreSQL on $PG_PORT: infra/ci/postgres.sh start"; exit 1; }
    if [[ -z $(psql_pg -c "SELECT 1 FROM pg_database WHERE datname = 'mlflow'") ]]; then
      psql_pg -c "CREATE DATABASE mlflow"
      log "created database mlflow on 127.0.0.1:$PG_PORT"
    fi
    stop_group   # a server that died and left its PID file (and maybe workers) behind
    mkdir -p "$STATE/artifacts"
    # setsid makes the exec'd server the leader of a new session and process group: the PID
    # written is the server's, and the group holds every process it spawns.
    # MLflow's job runner (GenAI scorers, trace rollups: eight huey processes, 1.5 GiB) is off.
    MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false \
      setsid bash -c 'echo $$ > "$1"; shift; exec "$@"' _ "$PIDFILE" \
      "$BIN" server --host 127.0.0.1 --port "$PORT" --workers "$WORKERS" \
      --backend-store-uri "$BACKEND" \
      --serve-artifacts --artifacts-destination "$STATE/artifacts" \
      </dev/null >"$STATE/server.log" 2>&1 &
    wait_for 5 "the PID file" test -s "$PIDFILE"
    wait_for "$START_LIMIT" "mlflow on $URL" settled || true
    if ! healthy; then
      log "mlflow did not answer $URL/health; the end of $STATE/server.log:"
      tail -n 20 "$STATE/server.log" >&2
      stop_group
      exit 1
    fi
    log "mlflow up on $URL (pid $(cat "$PIDFILE"), log $STATE/server.log)" ;;
  stop)
    stop_group
    if listening; then log "port $PORT still answers after stopping mlflow"; exit 1; fi
    log "mlflow stopped" ;;
  env) echo "export AEGIS_TEST_MLFLOW=$URL" ;;
  *) echo "usage: $0 install|start|stop|env" >&2; exit 2 ;;
esac
