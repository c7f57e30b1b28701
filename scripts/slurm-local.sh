#!/usr/bin/env bash
# A real SLURM cluster on this machine, for the SLURM executor's test (`run --executor
# slurm`; CI runs this) and its scaling benchmark. Installs Debian's slurm-wlm and
# munge when missing, writes a minimal slurm.conf without cgroups, and starts munged,
# slurmctld and slurmd in the background. Idempotent: a running cluster of the same
# shape is left alone.
#   scripts/slurm-local.sh [start]       # one node, this host, all its CPUs (the test's)
#   scripts/slurm-local.sh start --nodes N
#                                        # N slurmd on this host (wr1..wrN, one CPU each,
#                                        # ports 17001..), partitions n1..nN holding the
#                                        # first K nodes, and `all` (default)
#   scripts/slurm-local.sh start --scheduler-parameters batch_sched_delay=0
#                                        # SchedulerParameters for the cluster (the
#                                        # default waits up to 3 s to start a batch job)
#   scripts/slurm-local.sh stop
set -euo pipefail
STATE=${SLURM_TEST_STATE:-/tmp/wheelrail-slurm}
CONF=/etc/slurm/slurm.conf

stop() {
  pkill -x slurmd 2>/dev/null || true
  pkill -x slurmctld 2>/dev/null || true
  # slurmd and slurmctld leave their ports a moment after they exit
  for _ in $(seq 1 20); do
    pgrep -x slurmd >/dev/null || pgrep -x slurmctld >/dev/null || return 0
    sleep 0.5
  done
}

ACTION=start
NODES=0
SCHED_PARAMS=
while [[ $# -gt 0 ]]; do
  case "$1" in
    start | stop) ACTION=$1 ;;
    --nodes)
      NODES=${2:?--nodes needs a count}
      shift
      ;;
    --scheduler-parameters)
      SCHED_PARAMS=${2:?--scheduler-parameters needs a value}
      shift
      ;;
    *)
      echo "usage: $0 [start|stop] [--nodes N] [--scheduler-parameters P]" >&2
      exit 2
      ;;
  esac
  shift
done
if [[ "$ACTION" == stop ]]; then
  stop
  exit 0
fi
if ! [[ "$NODES" =~ ^[0-9]+$ ]] || ((NODES > 64)); then
  echo "--nodes: a count from 1 to 64, not \`$NODES\`" >&2
  exit 2
fi

if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q slurm-wlm munge >/dev/null
fi

HOST=$(hostname -s)
CPUS=$(nproc)
MEM_MB=$(($(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 512))
# the node lines decide the cluster's shape; a running cluster with this shape is kept
if ((NODES == 0)); then
  NODE_LINES="NodeName=$HOST CPUs=$CPUS RealMemory=$MEM_MB State=UNKNOWN
PartitionName=debug Nodes=$HOST Default=YES MaxTime=INFINITE State=UP"
  NODE_NAMES=()
  SPOOL=$STATE/spool
else
  # several slurmd on one host: each its own name (-N), port, spool, log and pid file
  NODE_LINES=""
  NODE_NAMES=()
  for i in $(seq 1 "$NODES"); do
    NODE_NAMES+=("wr$i")
    NODE_LINES+="NodeName=wr$i NodeHostname=$HOST NodeAddr=127.0.0.1 Port=$((17000 + i)) CPUs=1 RealMemory=$((MEM_MB / NODES)) State=UNKNOWN
"
  done
  for k in $(seq 1 "$NODES"); do
    NODE_LINES+="PartitionName=n$k Nodes=wr[1-$k] MaxTime=INFINITE State=UP
"
  done
  NODE_LINES+="PartitionName=all Nodes=wr[1-$NODES] Default=YES MaxTime=INFINITE State=UP"
  SPOOL=$STATE/spool/%n
fi
if [[ -n "$SCHED_PARAMS" ]]; then
  NODE_LINES="SchedulerParameters=$SCHED_PARAMS
$NODE_LINES"
fi

WANT=$((NODES == 0 ? 1 : NODES))
idle_nodes() { sinfo -h -N -o '%N %T' 2>/dev/null | grep -c ' idle$' || true; }
if [[ -f "$CONF" && "$(grep -E '^(SchedulerParameters|NodeName|PartitionName)=' "$CONF")" == "$NODE_LINES" ]] &&
  (($(idle_nodes) >= WANT)) && timeout 90 sbatch --wait --quiet --output=/dev/null --wrap true; then
  echo "slurm: already running"
  exit 0
fi

mkdir -p "$STATE"/{spool,ctld,log} /etc/slurm /run/munge /var/log/munge /var/lib/munge /etc/munge
for n in "${NODE_NAMES[@]}"; do mkdir -p "$STATE/spool/$n"; done
if [[ ! -s /etc/munge/munge.key ]]; then
  dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
fi
chown -R munge:munge /etc/munge /run/munge /var/log/munge /var/lib/munge 2>/dev/null || true
chmod 0700 /etc/munge && chmod 0400 /etc/munge/munge.key
pgrep -x munged >/dev/null || su -s /bin/sh munge -c "munged" || munged --force

cat >"$CONF" <<CONF
ClusterName=wheelrail-test
SlurmctldHost=$HOST
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
SchedulerType=sched/backfill
StateSaveLocation=$STATE/ctld
SlurmdSpoolDir=$SPOOL
SlurmctldLogFile=$STATE/log/slurmctld.log
SlurmdLogFile=$STATE/log/slurmd-%n.log
SlurmctldPidFile=$STATE/slurmctld.pid
SlurmdPidFile=$STATE/slurmd-%n.pid
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
$NODE_LINES
CONF

stop
# a cluster of another shape leaves its saved node and job state behind
rm -rf "$STATE/ctld"/*
nohup slurmctld -D >"$STATE/log/slurmctld.out" 2>&1 &
if ((NODES == 0)); then
  nohup slurmd -D >"$STATE/log/slurmd.out" 2>&1 &
else
  for n in "${NODE_NAMES[@]}"; do
    nohup slurmd -D -N "$n" >"$STATE/log/slurmd-$n.out" 2>&1 &
  done
fi
for _ in $(seq 1 60); do
  if (($(idle_nodes) >= WANT)); then
    # a node that is idle but never starts a job would hang the tests: try one
    if timeout 90 sbatch --wait --quiet --output=/dev/null --wrap true; then
      echo "slurm: $WANT node(s) idle ($( ((NODES == 0)) && echo "$HOST, $CPUS CPUs" || echo "wr1..wr$NODES on $HOST, one CPU each")), a job ran"
      exit 0
    fi
    break
  fi
  sleep 1
done
echo "slurm: the cluster did not come up; logs in $STATE/log" >&2
tail -n 20 "$STATE"/log/*.out "$STATE"/log/*.log >&2 || true
exit 1
