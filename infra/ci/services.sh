#!/usr/bin/env bash
# Start, stop or describe every service the suite can test against: PostgreSQL, an MLflow
# tracking server on it, and a one-node Slurm cluster with accounting.
#   infra/ci/services.sh install   # the Debian packages (root)
#   infra/ci/services.sh start     # all of them, then writes $AEGIS_SERVICES_DIR/env
#   source "$AEGIS_SERVICES_DIR/env"
#   infra/ci/services.sh stop      # all of them, by PID
# Idempotent: start on a running service and stop on a stopped one do nothing.
source "$(dirname "$0")/lib.sh"
HERE=$(cd "$(dirname "$0")" && pwd)
SERVICES=(postgres mlflow slurm)   # start order; stop runs backwards

case ${1:-} in
  install)
    for s in "${SERVICES[@]}"; do "$HERE/$s.sh" install; done ;;
  start)
    : > "$AEGIS_SERVICES_DIR/env"
    for s in "${SERVICES[@]}"; do
      "$HERE/$s.sh" start
      "$HERE/$s.sh" env >> "$AEGIS_SERVICES_DIR/env"
    done
    log "services up; source $AEGIS_SERVICES_DIR/env" ;;
  stop)
    for ((i = ${#SERVICES[@]} - 1; i >= 0; i--)); do "$HERE/${SERVICES[i]}.sh" stop || true; done ;;
  env)
    for s in "${SERVICES[@]}"; do "$HERE/$s.sh" env; done ;;
  *) echo "usage: $0 install|start|stop|env" >&2; exit 2 ;;
esac
