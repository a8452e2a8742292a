#!/usr/bin/env bash
# A one-node SLURM cluster on this machine, for trying `farc sweep --backend slurm` and for
# `make slurm-test`. Needs root and Debian/Ubuntu packages (installed here when missing).
#
#   experiments/slurm/cluster.sh up [--accounting]   # start (or keep) the cluster; prints SLURM_CONF
#   experiments/slurm/cluster.sh down                # stop every daemon it started (by PID)
#   experiments/slurm/cluster.sh status              # what runs
#
# Everything lives in $FARC_SLURM_DIR (default /tmp/farc-slurm): slurm.conf, state, logs, PID
# files. Clients need `export SLURM_CONF=$FARC_SLURM_DIR/slurm.conf`.
#
# The node: this host with all its CPUs ($FARC_SLURM_CPUS to give it more, shared), three
# partitions: `batch` (default), `steady` (never preempted) and `high`, whose jobs preempt batch
# jobs (PreemptMode=REQUEUE; the preempted job gets its --signal at once, then SIGTERM after
# GraceTime, $FARC_SLURM_GRACE_S, default 30 s). --accounting adds slurmdbd with a MariaDB of its own (sacct works,
# job states are exact); without it sacct fails, as on a cluster without accounting. `up` is
# idempotent: a running cluster with the same config is kept; another config (mode, CPUs)
# restarts slurmctld and slurmd (running jobs survive).
set -euo pipefail

DIR=${FARC_SLURM_DIR:-/tmp/farc-slurm}
CONF=$DIR/slurm.conf
NODE=$(hostname -s)
GRACE=${FARC_SLURM_GRACE_S:-30}

say() { echo "cluster: $*" >&2; }

wait_pidfile() { local i; for i in $(seq 80); do [[ -s $1 ]] && return 0; sleep 0.25; done; }

alive() { [[ -f $1 ]] && kill -0 "$(cat "$1")" 2>/dev/null; }

stop_pid() {  # stop_pid PIDFILE NAME: SIGTERM, wait up to 15 s, then SIGKILL
    local f=$1 name=$2 pid i
    alive "$f" || { rm -f "$f"; return 0; }
    pid=$(cat "$f")
    kill "$pid" 2>/dev/null || true
    for i in $(seq 60); do kill -0 "$pid" 2>/dev/null || break; sleep 0.25; done
    if kill -0 "$pid" 2>/dev/null; then say "$name ($pid) still runs after 15 s: SIGKILL"; kill -9 "$pid" 2>/dev/null || true; fi
    rm -f "$f"
    say "stopped $name ($pid)"
}

install_packages() {
    local need=()
    command -v slurmctld >/dev/null || need+=(slurmctld)
    command -v slurmd >/dev/null || need+=(slurmd)
    command -v sbatch >/dev/null || need+=(slurm-client)
    command -v munged >/dev/null || need+=(munge)
    if [[ ${1:-} == accounting ]]; then
        command -v slurmdbd >/dev/null || need+=(slurmdbd)
        command -v mariadbd >/dev/null || need+=(mariadb-server)
    fi
    ((${#need[@]})) || return 0
    [[ $(id -u) == 0 ]] || { say "needs root to install ${need[*]} (apt-get)"; exit 2; }
    command -v apt-get >/dev/null || { say "no apt-get: install ${need[*]} by hand"; exit 2; }
    say "installing ${need[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
}

write_conf() {  # write_conf accounting|plain PATH
    local cpus mem acct="" over=""
    cpus=${FARC_SLURM_CPUS:-$(nproc)}
    # more CPUs than the machine has (jobs share its cores): slurmd takes the config's count
    [[ $cpus == "$(nproc)" ]] || over="SlurmdParameters=config_overrides"
    mem=$(awk '/MemTotal/ {printf "%d", $2 / 1024 * 0.9}' /proc/meminfo)
    if [[ $1 == accounting ]]; then
        acct="AccountingStorageType=accounting_storage/slurmdbd
AccountingStorageHost=127.0.0.1
AccountingStoragePort=6819
JobCompType=jobcomp/none"
    else
        acct="AccountingStorageType=accounting_storage/none"
    fi
    cat >"$2" <<EOF
# written by experiments/slurm/cluster.sh ($1)
ClusterName=farc
SlurmctldHost=$NODE(127.0.0.1)
SlurmUser=root
SlurmdUser=root
SlurmctldPort=6817
SlurmdPort=6818
AuthType=auth/munge
AuthInfo=cred_expire=10
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
SchedulerParameters=sched_interval=5,bf_interval=5
ReturnToService=2
MpiDefault=none
KillWait=30
MinJobAge=300
PreemptType=preempt/partition_prio
PreemptMode=REQUEUE
SlurmctldParameters=preempt_send_user_signal
$acct
$over
NodeName=$NODE NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=batch Nodes=$NODE Default=YES MaxTime=INFINITE State=UP PriorityTier=1 GraceTime=$GRACE
PartitionName=steady Nodes=$NODE MaxTime=INFINITE State=UP PriorityTier=1 PreemptMode=OFF
PartitionName=high Nodes=$NODE MaxTime=INFINITE State=UP PriorityTier=10 PreemptMode=OFF
EOF
}

start_munge() {
    mkdir -p /run/munge /var/log/munge /var/lib/munge
    chown munge:munge /run/munge /var/log/munge /var/lib/munge
    if [[ -S /run/munge/munge.socket.2 ]] && munge -n </dev/null >/dev/null 2>&1; then return 0; fi
    [[ -f /etc/munge/munge.key ]] || { mungekey --create >/dev/null 2>&1 || true; chown munge:munge /etc/munge/munge.key; }
    # munged refuses to run as root; the package's user runs it
    runuser -u munge -- munged --pid-file=/run/munge/munged.pid
    cp /run/munge/munged.pid "$DIR/munged.pid"
    say "started munged ($(cat "$DIR/munged.pid"))"
}

start_mariadb() {
    alive "$DIR/mariadb.pid" && return 0
    local data=$DIR/mysql
    if [[ ! -d $data/mysql ]]; then
        mkdir -p "$data"; chown mysql:mysql "$data"
        mariadb-install-db --user=mysql --datadir="$data" --auth-root-authentication-method=socket >/dev/null
    fi
    mkdir -p "$DIR/run"; chown mysql:mysql "$DIR/run"
    mariadbd --user=mysql --datadir="$data" --socket="$DIR/run/mysql.sock" --pid-file="$DIR/run/mariadb.pid" \
        --bind-address=127.0.0.1 --port=3307 --skip-name-resolve >"$DIR/log/mariadb.log" 2>&1 &
    echo $! >"$DIR/mariadb.pid"
    local i
    for i in $(seq 120); do
        mariadb --socket="$DIR/run/mysql.sock" -e "select 1" >/dev/null 2>&1 && break
        sleep 0.25
    done
    mariadb --socket="$DIR/run/mysql.sock" -e "CREATE USER IF NOT EXISTS 'slurm'@'127.0.0.1' IDENTIFIED BY 'farc'; \
        GRANT ALL ON slurm_acct_db.* TO 'slurm'@'127.0.0.1'; FLUSH PRIVILEGES;"
    say "started mariadb ($(cat "$DIR/mariadb.pid"))"
}

start_slurmdbd() {
    alive "$DIR/slurmdbd.pid" && return 0
    cat >"$DIR/slurmdbd.conf" <<EOF
AuthType=auth/munge
DbdHost=localhost
DbdPort=6819
SlurmUser=root
PidFile=$DIR/slurmdbd.pid
LogFile=$DIR/log/slurmdbd.log
StorageType=accounting_storage/mysql
StorageHost=127.0.0.1
StorageLoc=slurm_acct_db
StoragePort=3307
StorageUser=slurm
StoragePass=farc
EOF
    chmod 600 "$DIR/slurmdbd.conf"
    SLURM_CONF=$CONF slurmdbd  # reads slurmdbd.conf beside slurm.conf
    wait_pidfile "$DIR/slurmdbd.pid"
    local i
    for i in $(seq 60); do timeout 5 env SLURM_CONF=$CONF sacctmgr -n list cluster >/dev/null 2>&1 && break; sleep 0.5; done
    timeout 10 env SLURM_CONF=$CONF sacctmgr -i add cluster farc >/dev/null 2>&1 || true
    say "started slurmdbd ($(cat "$DIR/slurmdbd.pid"))"
}

wait_idle() {
    local i st
    for i in $(seq 240); do
        st=$(SLURM_CONF=$CONF sinfo -h -n "$NODE" -o %T 2>/dev/null | head -1 || true)
        case $st in idle|mixed|allocated) say "node $NODE is $st"; return 0 ;; esac
        sleep 0.25
    done
    say "node $NODE did not come up (state: ${st:-none}); see $DIR/log/"
    exit 1
}

up() {
    local mode=plain
    [[ ${1:-} == --accounting ]] && mode=accounting
    [[ $(id -u) == 0 ]] || { say "needs root (it starts munged, slurmctld and slurmd)"; exit 2; }
    install_packages "$mode"
    mkdir -p "$DIR"/{state,spool,log}
    write_conf "$mode" "$CONF.new"
    if alive "$DIR/slurmctld.pid" && alive "$DIR/slurmd.pid" && cmp -s "$CONF.new" "$CONF"; then
        rm -f "$CONF.new"
        say "already up ($mode)"
    else
        stop_pid "$DIR/slurmd.pid" slurmd
        stop_pid "$DIR/slurmctld.pid" slurmctld
        mv "$CONF.new" "$CONF"
        echo "$mode" >"$DIR/mode"
        start_munge
        if [[ $mode == accounting ]]; then start_mariadb; start_slurmdbd; fi
        SLURM_CONF=$CONF slurmctld -f "$CONF"
        wait_pidfile "$DIR/slurmctld.pid"
        say "started slurmctld ($(cat "$DIR/slurmctld.pid"), $mode)"
        SLURM_CONF=$CONF slurmd -f "$CONF"
        wait_pidfile "$DIR/slurmd.pid"
        say "started slurmd ($(cat "$DIR/slurmd.pid"))"
    fi
    wait_idle
    echo "export SLURM_CONF=$CONF"
}

down() {
    [[ -d $DIR ]] || { say "nothing to stop ($DIR absent)"; return 0; }
    if alive "$DIR/slurmctld.pid"; then SLURM_CONF=$CONF scancel --quiet --full --state=PENDING,RUNNING,SUSPENDED 2>/dev/null || true; fi
    stop_pid "$DIR/slurmd.pid" slurmd
    stop_pid "$DIR/slurmctld.pid" slurmctld
    stop_pid "$DIR/slurmdbd.pid" slurmdbd
    stop_pid "$DIR/mariadb.pid" mariadb
    stop_pid "$DIR/munged.pid" munged
    rm -f "$DIR/mode"
}

status() {
    local f
    for f in munged mariadb slurmdbd slurmctld slurmd; do
        if alive "$DIR/$f.pid"; then echo "$f: running ($(cat "$DIR/$f.pid"))"; else echo "$f: stopped"; fi
    done
    [[ -f $DIR/mode ]] && echo "mode: $(cat "$DIR/mode")"
    if alive "$DIR/slurmctld.pid"; then SLURM_CONF=$CONF sinfo; fi
}

case ${1:-} in
    up) shift; up "$@" ;;
    down) down ;;
    status) status ;;
    *) echo "usage: $0 up [--accounting] | down | status" >&2; exit 2 ;;
esac
