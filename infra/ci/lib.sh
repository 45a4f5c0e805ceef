# Shared by the service scripts in infra/ci/: where state lives, PID files, waiting.
# Every daemon runs under $AEGIS_SERVICES_DIR, listens on 127.0.0.1 only, and is stopped by
# the PID it wrote there. Each service script takes start | stop | env; `env` prints the
# `export` lines that tests read (tests/services.py names them).
set -euo pipefail

AEGIS_SERVICES_DIR=${AEGIS_SERVICES_DIR:-/tmp/aegis-services}
export AEGIS_SERVICES_DIR
mkdir -p "$AEGIS_SERVICES_DIR"

log() { echo "[infra/ci] $*" >&2; }

# wait_for SECONDS DESCRIPTION COMMAND...: poll COMMAND once a second until it succeeds.
wait_for() {
  local limit=$1 what=$2; shift 2
  local i
  for ((i = 0; i < limit; i++)); do
    if "$@" >/dev/null 2>&1; then return 0; fi
    sleep 1
  done
  log "$what did not come up within ${limit}s"
  return 1
}

# stop_pidfile FILE [SIGNAL]: stop the process whose PID FILE holds, then wait for it to go.
stop_pidfile() {
  local file=$1 sig=${2:-TERM} pid i
  [[ -f $file ]] || return 0
  pid=$(head -n1 "$file")
  if [[ -n $pid ]] && kill -0 "$pid" 2>/dev/null; then
    kill "-$sig" "$pid" 2>/dev/null || true
    for ((i = 0; i < 30; i++)); do kill -0 "$pid" 2>/dev/null || break; sleep 0.5; done
    kill -0 "$pid" 2>/dev/null && kill -KILL "$pid" 2>/dev/null || true
  fi
  rm -f "$file"
}

# apt_install PACKAGE...: install what is missing (root; apt-get update first).
apt_install() {
  local missing=() p
  for p in "$@"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
  ((${#missing[@]})) || return 0
  log "installing ${missing[*]}"
  apt-get -o DPkg::Lock::Timeout=600 update -qq
  DEBIAN_FRONTEND=noninteractive apt-get -o DPkg::Lock::Timeout=600 install -y -qq "${missing[@]}" >/dev/null
}
