#!/usr/bin/env bash
# Slurm for the tests: a one-node cluster (node `localhost`, partition `debug`) with accounting,
# every daemon's state, spool, log, socket and PID file under $AEGIS_SERVICES_DIR/slurm, all on
# loopback: munged (its own key and socket) -> mariadbd (its own datadir, 127.0.0.1 only) ->
# slurmdbd -> slurmctld -> slurmd. Run as root; jobs run as whoever submits them.
#   infra/ci/slurm.sh install | start | stop | env
# `start` starts whichever daemon is not running (so it also brings back a slurmd a test killed)
# and resumes a node left DOWN or DRAINED; `stop` cancels the jobs left on the cluster, then
# stops the daemons in reverse order by their PID files. Ports: $AEGIS_SLURM_PORT (56817) and
# the next three (slurmd, slurmdbd, MariaDB).
source "$(dirname "$0")/lib.sh"
DIR=$AEGIS_SERVICES_DIR/slurm
CONF=$DIR/slurm.conf
DBD_CONF=$DIR/slurmdbd.conf
MUNGE_SOCKET=$DIR/munge/munge.socket
PORT=${AEGIS_SLURM_PORT:-56817}   # slurmctld; slurmd, slurmdbd and MariaDB take the next ports
SLURMD_PORT=$((PORT + 1)) DBD_PORT=$((PORT + 2)) DB_PORT=$((PORT + 3))
CLUSTER=aegis
DAEMONS=(munged mariadbd slurmdbd slurmctld slurmd)   # start order; stop runs backwards
export SLURM_CONF=$CONF

pidfile() { echo "$DIR/$1.pid"; }
running() { local f; f=$(pidfile "$1"); [[ -f $f ]] && kill -0 "$(head -n1 "$f")" 2>/dev/null; }
db() { mariadb --no-defaults --socket="$DIR/mysql/mysql.sock" -u root "$@"; }

write_config() {
  mkdir -p "$DIR"/{munge,mysql,state,spool,log}
  chmod 755 "$DIR/munge"   # clients of every user reach the socket; the key stays 0400
  [[ -f $DIR/munge/munge.key ]] || {
    dd if=/dev/urandom of="$DIR/munge/munge.key" bs=1024 count=1 status=none
    chmod 400 "$DIR/munge/munge.key"
  }
  local cpus mem
  cpus=$(nproc)
  mem=$(awk '/MemTotal/ {print int($2 / 1024)}' /proc/meminfo)
  cat > "$CONF" <<EOF
ClusterName=$CLUSTER
SlurmctldHost=localhost(127.0.0.1)
SlurmctldPort=$PORT
SlurmdPort=$SLURMD_PORT
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$MUNGE_SOCKET
CredType=cred/munge
# bind to the address localhost resolves to (127.0.0.1), never to every interface
CommunicationParameters=NoInAddrAny,NoCtldInAddrAny
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool/%n
SlurmctldPidFile=$(pidfile slurmctld)
SlurmdPidFile=$(pidfile slurmd)
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/slurmdbd
AccountingStorageHost=localhost
AccountingStoragePort=$DBD_PORT
# for slurmdbd connections, Slurm takes munged's socket from here, not from AuthInfo
AccountingStoragePass=$MUNGE_SOCKET
MpiDefault=none
MailProg=/bin/true
ReturnToService=2
# the tests' jobs end within seconds of a signal; a cluster's defaults (30 s, 300 s) would make
# every cancel, time limit and node failure take minutes
KillWait=2
SlurmdTimeout=10
MinJobAge=60
SchedulerParameters=sched_interval=1
NodeName=localhost NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=debug Nodes=localhost Default=YES MaxTime=INFINITE State=UP
EOF
  # slurmdbd refuses a config file that others can read (it holds the database password)
  (umask 077; cat > "$DBD_CONF" <<EOF
DbdHost=localhost
DbdAddr=127.0.0.1
DbdPort=$DBD_PORT
CommunicationParameters=NoInAddrAny
SlurmUser=root
AuthType=auth/munge
AuthInfo=socket=$MUNGE_SOCKET
PidFile=$(pidfile slurmdbd)
LogFile=$DIR/log/slurmdbd.log
StorageType=accounting_storage/mysql
StorageHost=127.0.0.1
StoragePort=$DB_PORT
StorageUser=slurm
StoragePass=slurm
StorageLoc=slurm_acct_db
EOF
  )
}

start_munged() {
  munged --force --socket="$MUNGE_SOCKET" --key-file="$DIR/munge/munge.key" \
    --pid-file="$(pidfile munged)" --log-file="$DIR/log/munged.log" --seed-file="$DIR/munge/seed"
  wait_for 10 munged munge -S "$MUNGE_SOCKET" -n
}

start_mariadbd() {
  if [[ ! -d $DIR/mysql/mysql ]]; then
    mariadb-install-db --no-defaults --user=root --datadir="$DIR/mysql" \
      --auth-root-authentication-method=socket >"$DIR/log/mariadb-install.log" 2>&1
  fi
  # its own datadir, socket and port, loopback only: the system's /var/lib/mysql is not touched
  mariadbd --no-defaults --user=root --datadir="$DIR/mysql" --socket="$DIR/mysql/mysql.sock" \
    --pid-file="$(pidfile mariadbd)" --bind-address=127.0.0.1 --port="$DB_PORT" \
    --log-error="$DIR/log/mariadbd.log" --innodb-buffer-pool-size=128M \
    --innodb-lock-wait-timeout=900 >/dev/null 2>&1 &
  wait_for 30 mariadbd db -e "SELECT 1"
  db -e "CREATE USER IF NOT EXISTS 'slurm'@'127.0.0.1' IDENTIFIED BY 'slurm';
         CREATE USER IF NOT EXISTS 'slurm'@'localhost' IDENTIFIED BY 'slurm';
         GRANT ALL ON slurm_acct_db.* TO 'slurm'@'127.0.0.1';
         GRANT ALL ON slurm_acct_db.* TO 'slurm'@'localhost';"
}

start_slurmdbd() {
  slurmdbd   # reads slurmdbd.conf next to $SLURM_CONF
  wait_for 30 slurmdbd sacctmgr -i list cluster
  # the cluster must be known to the database before slurmctld registers; root's default account
  # lets its jobs be recorded (accounting is on, enforcement is off)
  if ! sacctmgr -n -P list cluster format=cluster | grep -qx "$CLUSTER"; then
    sacctmgr -i add cluster "$CLUSTER" >/dev/null
  fi
  if ! sacctmgr -n -P list user root format=user | grep -qx root; then
    sacctmgr -i add user root account=root cluster="$CLUSTER" >/dev/null 2>&1 || true
  fi
}

start_slurmctld() { slurmctld; wait_for 30 slurmctld scontrol ping; }
start_slurmd() { slurmd -N localhost; }

node_idle() { [[ $(sinfo -h -n localhost -o %T) == idle ]]; }

case ${1:-} in
  install) apt_install slurm-wlm munge mariadb-server slurmdbd ;;
  start)
    command -v slurmctld >/dev/null || { log "no Slurm: infra/ci/slurm.sh install"; exit 1; }
    write_config
    started=()
    for d in "${DAEMONS[@]}"; do
      running "$d" && continue
      "start_$d"
      started+=("$d")
    done
    # a node a test took down (or that slurmd left DOWN) comes back
    state=$(sinfo -h -n localhost -o %T 2>/dev/null || true)
    if [[ $state == down* || $state == drain* ]]; then
      scontrol update nodename=localhost state=resume || true
    fi
    wait_for 60 "node localhost idle" node_idle
    wait_for 30 sacct sacct -n -X --starttime=now
    if ((${#started[@]})); then
      log "slurm up (started ${started[*]}; cluster $CLUSTER, node localhost idle, SLURM_CONF=$CONF)"
    else
      log "slurm already up (SLURM_CONF=$CONF)"
    fi ;;
  stop)
    # jobs first: a slurmstepd outlives its slurmd, and would run on with the cluster gone
    if running slurmctld; then
      jobs=$(squeue -h -o %i 2>/dev/null || true)
      if [[ -n $jobs ]]; then
        # shellcheck disable=SC2086
        scancel $jobs || true
        wait_for 30 "jobs to end" bash -c '[[ -z $(squeue -h -o %i) ]]' || true
      fi
    fi
    for ((i = ${#DAEMONS[@]} - 1; i >= 0; i--)); do stop_pidfile "$(pidfile "${DAEMONS[i]}")"; done
    log "slurm stopped" ;;
  env)
    echo "export SLURM_CONF=$CONF"
    echo "export AEGIS_TEST_SLURM=1" ;;
  *) echo "usage: $0 install|start|stop|env" >&2; exit 2 ;;
esac
