#!/usr/bin/env bash
# The project's images, built and run for real without Docker Hub: Debian's docker.io (dockerd on
# a unix socket under $AEGIS_SERVICES_DIR/docker, no bridge, no iptables), a base image made with
# debootstrap from the Debian mirror apt already uses, and the Python packages from a wheelhouse
# that pip fills on the host (the CPU torch wheel included) and serves to the build on 127.0.0.1.
#   infra/ci/docker.sh install   # docker.io and debootstrap (root)
#   infra/ci/docker.sh start     # dockerd
#   infra/ci/docker.sh base      # aegis-base:<suite> from debootstrap (skipped if present)
#   infra/ci/docker.sh build     # aegis:ci from ../../Dockerfile
#   infra/ci/docker.sh smoke     # in aegis:ci: `aegis --help`, the smoke sweep (no network)
#   infra/ci/docker.sh ci        # start, base, build, smoke, each step's wall time and the load
#   infra/ci/docker.sh services  # aegis-services:ci from services.Dockerfile, then compose's mlflow
#                                # command with its healthcheck, and optuna-dashboard, in it
#   infra/ci/docker.sh stop      # dockerd (and its containerd), by PID
#   infra/ci/docker.sh env       # DOCKER_HOST and AEGIS_TEST_DOCKER for tests/test_infra.py
# Images persist in the data root: AEGIS_DOCKER_ROOT (default $AEGIS_SERVICES_DIR/docker/root)
# set to a kept directory makes a later run reuse the base image and the build's cached layers.
source "$(dirname "$0")/lib.sh"
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
DIR=$AEGIS_SERVICES_DIR/docker
DATA_ROOT=${AEGIS_DOCKER_ROOT:-$DIR/root}
SOCK=$DIR/docker.sock
PIDFILE=$DIR/dockerd.pid
WHEELS=$DIR/wheels
WHEEL_PORT=${AEGIS_DOCKER_WHEEL_PORT:-55100}
SUITE=$(. /etc/os-release && echo "$VERSION_CODENAME")
BASE_IMAGE=aegis-base:$SUITE
IMAGE=aegis:ci
SERVICES_IMAGE=aegis-services:ci
# what the base gives the Dockerfiles, as python:3.11-slim does: python3 with venv and headers,
# and the C++ compiler torch.compile's CPU kernels need (so the build's apt step is skipped)
BASE_PACKAGES=python3,python3-venv,python3-dev,g++,ca-certificates
# the versions the suite ran with (the project's venv), the CPU torch wheel from PIP_FIND_LINKS
VENV_PIP=$ROOT/.venv/bin/pip
TORCH=torch==2.13.0+cpu
SERVICES_PINS=(mlflow==3.18.0 optuna==5.1.0 optuna-dashboard==0.21.0)
SMOKE_LIMIT=600   # seconds for the smoke sweep in the container (2 alphas x 2 seeds)
export DOCKER_HOST=unix://$SOCK

# Debian's client, not whatever else is on PATH (its API matches the daemon's)
dk() { /usr/bin/docker "$@"; }
up() { [[ -S $SOCK ]] && dk info >/dev/null 2>&1; }
mirror() {
  local uri
  uri=$(awk '/^URIs:/ {print $2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || true)
  [[ -n $uri ]] || uri=$(awk '/^deb / && $0 !~ /security/ {print $2; exit}' /etc/apt/sources.list 2>/dev/null || true)
  echo "${uri:-http://deb.debian.org/debian}"
}
has_image() { dk image inspect "$1" >/dev/null 2>&1; }
load() { cut -d' ' -f1-3 /proc/loadavg; }

start_dockerd() {
  if up; then log "dockerd already up on $SOCK"; return 0; fi
  command -v dockerd >/dev/null || { log "no dockerd: infra/ci/docker.sh install"; exit 1; }
  stop_pidfile "$PIDFILE"
  mkdir -p "$DIR" "$DATA_ROOT"
  # unix socket only; no bridge and no iptables rules, so containers get --network none or host
  setsid dockerd --host "unix://$SOCK" --data-root "$DATA_ROOT" --exec-root "$DIR/exec" \
    --pidfile "$PIDFILE" --bridge=none --iptables=false --ip6tables=false \
    </dev/null >"$DIR/dockerd.log" 2>&1 &
  wait_for 60 "dockerd on $SOCK" up || { tail -n 20 "$DIR/dockerd.log" >&2; exit 1; }
  log "dockerd up on $SOCK (pid $(cat "$PIDFILE"), data root $DATA_ROOT)"
}

make_base() {
  if has_image "$BASE_IMAGE"; then log "$BASE_IMAGE already built"; return 0; fi
  local rootfs=$DIR/rootfs
  rm -rf "$rootfs"
  log "debootstrap $SUITE from $(mirror) (minbase + $BASE_PACKAGES)"
  debootstrap --variant=minbase --include="$BASE_PACKAGES" "$SUITE" "$rootfs" "$(mirror)" \
    >"$DIR/debootstrap.log" 2>&1 || { tail -n 20 "$DIR/debootstrap.log" >&2; exit 1; }
  rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/*
  tar -C "$rootfs" --numeric-owner -c . \
    | dk import --change 'ENV LANG=C.UTF-8' --change 'CMD ["bash"]' - "$BASE_IMAGE" >/dev/null
  rm -rf "$rootfs"
  log "$BASE_IMAGE: $(dk image inspect -f '{{.Size}}' "$BASE_IMAGE" | numfmt --to=iec)"
}

# fill_wheels: every wheel both images install, at the venv's versions (`pip freeze` as constraints)
fill_wheels() {
  [[ -x $VENV_PIP ]] || { log "no $VENV_PIP: make setup"; exit 1; }
  mkdir -p "$WHEELS"
  "$VENV_PIP" freeze --exclude-editable 2>/dev/null | grep -v '^aegis' >"$DIR/constraints.txt"
  (cd "$ROOT" && "$VENV_PIP" download --quiet --dest "$WHEELS" -c "$DIR/constraints.txt" \
    "$TORCH" '.[postgres]' "${SERVICES_PINS[@]}" setuptools wheel) >"$DIR/pip-download.log" 2>&1 \
    || { log "pip download failed; the end of $DIR/pip-download.log:"; tail -n 20 "$DIR/pip-download.log" >&2; exit 1; }
  ls "$WHEELS"/torch-2.13.0+cpu-*.whl >/dev/null || { log "no CPU torch wheel in $WHEELS"; exit 1; }
  if ls "$WHEELS"/nvidia_* >/dev/null 2>&1; then log "a CUDA wheel reached $WHEELS"; exit 1; fi
}

# build_with_wheels TAG DOCKERFILE CONTEXT: the build reaches the wheelhouse over the host's
# loopback (--network host) and pip is told to use nothing else (PIP_NO_INDEX).
build_with_wheels() {
  local tag=$1 dockerfile=$2 context=$3 server rc=0
  python3 -m http.server --bind 127.0.0.1 --directory "$WHEELS" "$WHEEL_PORT" \
    >"$DIR/wheels-http.log" 2>&1 &
  server=$!
  wait_for 10 "the wheelhouse on $WHEEL_PORT" curl -fsS "http://127.0.0.1:$WHEEL_PORT/" \
    || { kill "$server"; exit 1; }
  dk build --network host --tag "$tag" --file "$dockerfile" \
    --build-arg "BASE=$BASE_IMAGE" --build-arg PIP_NO_INDEX=1 \
    --build-arg "PIP_FIND_LINKS=http://127.0.0.1:$WHEEL_PORT/" \
    "$context" >"$DIR/build-${tag%%:*}.log" 2>&1 || rc=$?
  kill "$server" 2>/dev/null; wait "$server" 2>/dev/null || true
  if ((rc)); then log "building $tag failed; the end of $DIR/build-${tag%%:*}.log:"; tail -n 30 "$DIR/build-${tag%%:*}.log" >&2; exit 1; fi
  log "$tag: $(dk image inspect -f '{{.Size}}' "$tag" | numfmt --to=iec)"
}

need_base() { has_image "$BASE_IMAGE" || { log "no $BASE_IMAGE: infra/ci/docker.sh base"; exit 1; }; }

smoke_aegis() {
  local out=$DIR/smoke rc=0
  has_image "$IMAGE" || { log "no $IMAGE: infra/ci/docker.sh build"; exit 1; }
  dk run --rm --network none "$IMAGE" --help >"$DIR/help.txt"
  for command in train eval data oracle sweep study table curves report ui; do
    grep -qw "$command" "$DIR/help.txt" || { log "aegis --help in $IMAGE lacks '$command'"; exit 1; }
  done
  log "aegis --help in $IMAGE: exit 0, every subcommand listed"
  # The sweep's data: a small file rolled out by the package's behavior policies inside the image
  # (so their weights were installed), as {Task}.hdf5, which the lookup takes before building the
  # full built-in dataset (that took ~250 s on loaded cores). The store is ./mlflow.db; no network.
  rm -rf "$out"; mkdir -p "$out/data"
  dk run --rm -i --network none -v "$out:/work/out" --entrypoint python "$IMAGE" - \
    <"$(dirname "$0")/smoke_data.py" >"$out/data.log" 2>&1 \
    || { log "making the smoke data in $IMAGE failed:"; tail -n 20 "$out/data.log" >&2; exit 1; }
  log "smoke data in $IMAGE: $(tail -n 1 "$out/data.log")"
  timeout "$SMOKE_LIMIT" /usr/bin/docker run --rm --network none \
    -v "$ROOT/sweeps:/work/sweeps:ro" -v "$out:/work/out" -w /work/out \
    -e AEGIS_DATA_DIR=/work/out/data "$IMAGE" \
    sweep /work/sweeps/smoke.toml --no-progress >"$out/sweep.log" 2>&1 || rc=$?
  if ((rc)) || ! grep -q "sweep smoke: 4 finished, 0 skipped (already FINISHED), 0 failed, 0 killed" "$out/sweep.log"; then
    log "the smoke sweep in $IMAGE did not finish its 4 jobs (exit $rc); the end of its log:"
    tail -n 30 "$out/sweep.log" >&2
    exit 1
  fi
  log "smoke sweep in $IMAGE: $(grep -o 'sweep smoke: 4 finished[^.]*' "$out/sweep.log")"
}

# smoke_services: compose's mlflow command and healthcheck, on SQLite (the stack's PostgreSQL
# image cannot be pulled here), and optuna-dashboard on an Optuna storage, in aegis-services:ci.
smoke_services() {
  local name=aegis-ci-mlflow dash=aegis-ci-dashboard ok=0
  has_image "$SERVICES_IMAGE" || { log "no $SERVICES_IMAGE: infra/ci/docker.sh build"; exit 1; }
  dk rm -f "$name" "$dash" >/dev/null 2>&1 || true
  dk run -d --name "$name" --network none "$SERVICES_IMAGE" \
    mlflow server --backend-store-uri sqlite:////home/aegis/mlflow.db --serve-artifacts \
    --artifacts-destination /mlartifacts --host 127.0.0.1 --port 5000 --workers 1 >/dev/null
  # compose.yaml's healthcheck, run in the container as Docker would run it
  wait_for 180 "mlflow server in $SERVICES_IMAGE" dk exec "$name" python -c \
    "import urllib.request; urllib.request.urlopen('http://127.0.0.1:5000/health', timeout=5)" && ok=1
  ((ok)) || dk logs "$name" 2>&1 | tail -n 20 >&2
  dk rm -f "$name" >/dev/null
  ((ok)) || exit 1
  log "mlflow server in $SERVICES_IMAGE answered /health (compose's healthcheck)"
  ok=0
  dk run -d --name "$dash" --network none "$SERVICES_IMAGE" bash -c \
    'python -c "import optuna; optuna.create_study(study_name=\"ci\", storage=\"sqlite:////home/aegis/optuna.db\")" &&
     exec optuna-dashboard sqlite:////home/aegis/optuna.db --host 127.0.0.1 --port 8080' >/dev/null
  wait_for 120 "optuna-dashboard in $SERVICES_IMAGE" dk exec "$dash" python -c \
    "import urllib.request, json; r = urllib.request.urlopen('http://127.0.0.1:8080/api/studies', timeout=5); assert json.load(r)['study_summaries'][0]['study_name'] == 'ci'" && ok=1
  ((ok)) || dk logs "$dash" 2>&1 | tail -n 20 >&2
  dk rm -f "$dash" >/dev/null
  ((ok)) || exit 1
  log "optuna-dashboard in $SERVICES_IMAGE listed the study"
}

# timed NAME COMMAND...: run COMMAND, then print its wall time and the load average before/after
timed() {
  local what=$1 t0 before; shift
  t0=$(date +%s); before=$(load)
  "$@"
  log "$what: $(($(date +%s) - t0)) s (load average before: $before, after: $(load))"
}

case ${1:-} in
  install) apt_install docker.io debootstrap ;;
  start) start_dockerd ;;
  base) start_dockerd; make_base ;;
  build) start_dockerd; need_base; fill_wheels; build_with_wheels "$IMAGE" "$ROOT/Dockerfile" "$ROOT" ;;
  smoke) start_dockerd; smoke_aegis ;;
  ci)
    t0=$(date +%s)
    timed "dockerd start" start_dockerd
    timed "base image ($BASE_IMAGE)" make_base
    timed "wheelhouse" fill_wheels
    timed "build $IMAGE" build_with_wheels "$IMAGE" "$ROOT/Dockerfile" "$ROOT"
    timed "aegis --help and the smoke sweep in $IMAGE" smoke_aegis
    log "docker step: $(($(date +%s) - t0)) s in all" ;;
  services)
    # not in ci: its build costs minutes more (it shares no layer with aegis:ci)
    start_dockerd; need_base; fill_wheels
    timed "build $SERVICES_IMAGE" build_with_wheels "$SERVICES_IMAGE" "$ROOT/infra/services.Dockerfile" "$ROOT/infra"
    timed "mlflow server and optuna-dashboard in $SERVICES_IMAGE" smoke_services ;;
  stop)
    stop_pidfile "$PIDFILE"
    # dockerd leaves its default network namespace bind-mounted under the exec root
    awk -v d="$DIR/" 'index($2, d) == 1 {print $2}' /proc/mounts | sort -r \
      | while read -r m; do umount "$m" || log "could not unmount $m"; done
    if [[ -S $SOCK ]] && up; then log "dockerd still answers on $SOCK"; exit 1; fi
    log "dockerd stopped" ;;
  env)
    echo "export DOCKER_HOST=unix://$SOCK"
    echo "export AEGIS_TEST_DOCKER=$IMAGE" ;;
  *) echo "usage: $0 install|start|base|build|smoke|ci|services|stop|env" >&2; exit 2 ;;
esac
