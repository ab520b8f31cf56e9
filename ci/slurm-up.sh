#!/usr/bin/env bash
# Bring up a one-node SLURM cluster on this machine from Debian's packages (slurm-wlm 22.05,
# munge, slurmdbd on MariaDB), for the cluster-path test (tests/test_slurm.py) and for anyone
# who wants to try `workflow/profiles/slurm` locally. Needs root (or sudo) and apt.
#
#   ci/slurm-up.sh          install what is missing, configure, start; idempotent
#   ci/slurm-up.sh --down   stop the daemons (configuration and accounting data stay)
#
# One line per step; a step that fails stops the script with its name and the log to read.
# Every wait is bounded. Accounting is on (slurmdbd): the Snakemake SLURM executor polls
# `sacct`, which without it answers "accounting storage is disabled".
set -euo pipefail

CLUSTER=${LMEE_SLURM_CLUSTER:-lmee}
PARTITION=${LMEE_SLURM_PARTITION:-main}
ACCOUNT=${LMEE_SLURM_ACCOUNT:-lmee}
DB_PASS=${LMEE_SLURM_DB_PASS:-lmee-slurmdbd}
ETC=/etc/slurm
LOG=/var/log/slurm
STATE=/var/lib/slurm
USER_NAME=$(id -un)
SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo -n"

t_start=$(date +%s)
step() { printf 'slurm-up: %-60s' "$1"; CURRENT="$1"; }
ok() { echo "ok${1:+ ($1)}"; }
fail() { echo "FAIL"; echo "slurm-up: step '$CURRENT' failed: $1" >&2; exit 1; }
# wait_for SECONDS COMMAND...: retry every 0.5 s until COMMAND succeeds
wait_for() {
    local limit=$1; shift
    local end=$(( $(date +%s) + limit ))
    until "$@" >/dev/null 2>&1; do
        [ "$(date +%s)" -lt "$end" ] || return 1
        sleep 0.5
    done
}

if [ "${1:-}" = "--down" ]; then
    for d in slurmd slurmctld slurmdbd; do $SUDO pkill -x "$d" || true; done
    echo "slurm-up: daemons stopped"
    exit 0
fi

step "packages (slurm-wlm slurmdbd munge mariadb)"
need=()
for p in slurm-wlm slurmdbd munge mariadb-server; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || need+=("$p")
done
if [ ${#need[@]} -gt 0 ]; then
    { $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}"; } \
        >/tmp/slurm-up-apt.log 2>&1 || fail "apt-get install ${need[*]} (see /tmp/slurm-up-apt.log)"
    ok "installed ${need[*]}"
else
    ok "present"
fi

HOST=$(hostname -s)
CPUS=$(nproc)
MEM_MB=$(awk '/MemTotal/ {print int($2 / 1024 * 0.9)}' /proc/meminfo)

step "munge key and daemon"
# munged refuses a key, log or state directory owned by another user, and needs /run/munge.
$SUDO install -d -o munge -g munge -m 0755 /run/munge
$SUDO install -d -o munge -g munge -m 0700 /etc/munge /var/lib/munge
$SUDO install -d -o munge -g munge -m 0700 /var/log/munge
if ! $SUDO test -s /etc/munge/munge.key; then
    $SUDO dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none || fail "writing /etc/munge/munge.key"
fi
$SUDO chown munge:munge /etc/munge/munge.key
$SUDO chmod 0400 /etc/munge/munge.key
if ! munge -n 2>/dev/null | unmunge >/dev/null 2>&1; then
    $SUDO runuser -u munge -- /usr/sbin/munged --force >/tmp/slurm-up-munge.log 2>&1 \
        || fail "munged did not start (see /tmp/slurm-up-munge.log, /var/log/munge/munged.log)"
    wait_for 10 sh -c 'munge -n | unmunge' || fail "munge -n | unmunge does not answer (see /var/log/munge/munged.log)"
fi
ok

step "mariadb and the accounting database"
if ! mysqladmin ping >/dev/null 2>&1; then
    $SUDO install -d -o mysql -g mysql -m 0755 /run/mysqld
    ($SUDO /usr/bin/mysqld_safe --skip-syslog >/tmp/slurm-up-mysqld.log 2>&1 &)
    wait_for 30 mysqladmin ping || fail "mariadb did not answer mysqladmin ping within 30 s (see /tmp/slurm-up-mysqld.log)"
fi
$SUDO mysql -e "CREATE DATABASE IF NOT EXISTS slurm_acct_db;
    CREATE USER IF NOT EXISTS 'slurm'@'localhost' IDENTIFIED BY '${DB_PASS}';
    GRANT ALL ON slurm_acct_db.* TO 'slurm'@'localhost'; FLUSH PRIVILEGES;" \
    || fail "creating database slurm_acct_db and user slurm (mysql as root)"
ok

step "configuration in $ETC (host $HOST, $CPUS CPUs, $MEM_MB MB)"
$SUDO install -d -o slurm -g slurm -m 0755 "$LOG" "$STATE" "$STATE/ctld" "$STATE/d" /run/slurm
conf=$(mktemp)
cat >"$conf" <<EOF
# Written by lmee ci/slurm-up.sh: a one-node cluster for the cluster-path test.
ClusterName=$CLUSTER
SlurmctldHost=$HOST
SlurmUser=slurm
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=$STATE/ctld
SlurmdSpoolDir=$STATE/d
SlurmctldPidFile=/run/slurm/slurmctld.pid
SlurmdPidFile=/run/slurm/slurmd.pid
SlurmctldLogFile=$LOG/slurmctld.log
SlurmdLogFile=$LOG/slurmd.log
# No cgroups in a container: plain process tracking, no task confinement.
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/linux
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
SchedulerType=sched/backfill
AccountingStorageType=accounting_storage/slurmdbd
AccountingStorageHost=localhost
AccountingStorageEnforce=associations
# the executor's rule_<name> comment, so sacct tells which rule a job was
AccountingStoreFlags=job_comment
ReturnToService=2
MinJobAge=300
SlurmctldTimeout=30
SlurmdTimeout=30
NodeName=$HOST CPUs=$CPUS RealMemory=$MEM_MB State=UNKNOWN
PartitionName=$PARTITION Nodes=$HOST Default=YES MaxTime=INFINITE State=UP
EOF
changed=0
cmp -s "$conf" "$ETC/slurm.conf" || changed=1
$SUDO install -o slurm -g slurm -m 0644 "$conf" "$ETC/slurm.conf"
cat >"$conf" <<EOF
# Written by lmee ci/slurm-up.sh
AuthType=auth/munge
DbdHost=localhost
SlurmUser=slurm
LogFile=$LOG/slurmdbd.log
PidFile=/run/slurm/slurmdbd.pid
StorageType=accounting_storage/mysql
StorageHost=localhost
StorageUser=slurm
StoragePass=$DB_PASS
StorageLoc=slurm_acct_db
EOF
$SUDO install -o slurm -g slurm -m 0600 "$conf" "$ETC/slurmdbd.conf"
rm -f "$conf"
ok

step "slurmdbd"
if ! pgrep -x slurmdbd >/dev/null; then
    $SUDO /usr/sbin/slurmdbd || fail "slurmdbd did not start (see $LOG/slurmdbd.log)"
fi
wait_for 30 sacctmgr -n list cluster || fail "sacctmgr cannot reach slurmdbd within 30 s (see $LOG/slurmdbd.log)"
ok

step "cluster, account and user in accounting"
sacctmgr -n list cluster format=cluster | grep -qw "$CLUSTER" \
    || $SUDO sacctmgr -i add cluster "$CLUSTER" >/dev/null || fail "sacctmgr add cluster $CLUSTER"
sacctmgr -n list account format=account | grep -qw "$ACCOUNT" \
    || $SUDO sacctmgr -i add account "$ACCOUNT" cluster="$CLUSTER" description=lmee organization=lmee >/dev/null \
    || fail "sacctmgr add account $ACCOUNT"
for u in "$USER_NAME" ${SUDO_USER:-}; do
    sacctmgr -n list assoc user="$u" account="$ACCOUNT" cluster="$CLUSTER" format=user | grep -qw "$u" \
        || $SUDO sacctmgr -i add user "$u" account="$ACCOUNT" cluster="$CLUSTER" >/dev/null \
        || fail "sacctmgr add user $u"
done
ok "cluster $CLUSTER, account $ACCOUNT, user $USER_NAME"

step "slurmctld and slurmd"
if pgrep -x slurmctld >/dev/null; then
    [ "$changed" = 0 ] || $SUDO scontrol reconfigure || fail "scontrol reconfigure after slurm.conf changed"
else
    $SUDO /usr/sbin/slurmctld || fail "slurmctld did not start (see $LOG/slurmctld.log)"
fi
wait_for 30 scontrol ping || fail "scontrol ping: no slurmctld within 30 s (see $LOG/slurmctld.log)"
pgrep -x slurmd >/dev/null || $SUDO /usr/sbin/slurmd || fail "slurmd did not start (see $LOG/slurmd.log)"
node_up() { sinfo -h -N -n "$HOST" -o %t | grep -Eq '^(idle|mix|alloc)'; }
if ! wait_for 30 node_up; then
    $SUDO scontrol update nodename="$HOST" state=resume >/dev/null 2>&1 || true
    wait_for 15 node_up || fail "node $HOST is $(sinfo -h -N -n "$HOST" -o %t) (see $LOG/slurmd.log)"
fi
ok "$(sinfo -h -o '%P %a %D %t' | head -1)"

step "a test job through sbatch and sacct"
jid=$(sbatch --parsable -A "$ACCOUNT" -p "$PARTITION" -o /dev/null --wrap "true") || fail "sbatch"
done_ok() { sacct -n -X -j "$jid" -o State | grep -q COMPLETED; }
wait_for 60 done_ok || fail "job $jid is '$(sacct -n -X -j "$jid" -o State | xargs)' after 60 s"
ok "job $jid COMPLETED"

echo "slurm-up: cluster $CLUSTER up in $(( $(date +%s) - t_start )) s (partition $PARTITION, account $ACCOUNT)"
