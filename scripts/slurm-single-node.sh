#!/usr/bin/env bash
# A real single-node SLURM cluster on this machine, for the SLURM executor's test
# (`run --executor slurm`; CI runs this). Installs Debian's slurm-wlm and
# munge when missing, writes a minimal slurm.conf without cgroups, and starts munged,
# slurmctld and slurmd in the background. Idempotent: a running cluster is left alone.
#   scripts/slurm-single-node.sh start   # (default) install, configure, start, wait
#   scripts/slurm-single-node.sh stop
set -euo pipefail
STATE=${SLURM_TEST_STATE:-/tmp/wheelrail-slurm}
CONF=/etc/slurm/slurm.conf

stop() {
  pkill -x slurmd 2>/dev/null || true
  pkill -x slurmctld 2>/dev/null || true
}

if [[ "${1:-start}" == "stop" ]]; then
  stop
  exit 0
fi

if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q slurm-wlm munge >/dev/null
fi

if sinfo -h -o %T 2>/dev/null | grep -q idle && timeout 90 sbatch --wait --quiet --output=/dev/null --wrap true; then
  echo "slurm: already running"
  exit 0
fi

mkdir -p "$STATE"/{spool,ctld,log} /etc/slurm /run/munge /var/log/munge /var/lib/munge /etc/munge
if [[ ! -s /etc/munge/munge.key ]]; then
  dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
fi
chown -R munge:munge /etc/munge /run/munge /var/log/munge /var/lib/munge 2>/dev/null || true
chmod 0700 /etc/munge && chmod 0400 /etc/munge/munge.key
pgrep -x munged >/dev/null || su -s /bin/sh munge -c "munged" || munged --force

HOST=$(hostname -s)
CPUS=$(nproc)
MEM_MB=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 512 ))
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
SlurmdSpoolDir=$STATE/spool
SlurmctldLogFile=$STATE/log/slurmctld.log
SlurmdLogFile=$STATE/log/slurmd.log
SlurmctldPidFile=$STATE/slurmctld.pid
SlurmdPidFile=$STATE/slurmd.pid
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
NodeName=$HOST CPUs=$CPUS RealMemory=$MEM_MB State=UNKNOWN
PartitionName=debug Nodes=$HOST Default=YES MaxTime=INFINITE State=UP
CONF

stop
nohup slurmctld -D >"$STATE/log/slurmctld.out" 2>&1 &
nohup slurmd -D >"$STATE/log/slurmd.out" 2>&1 &
for _ in $(seq 1 60); do
  if sinfo -h -o %T 2>/dev/null | grep -q idle; then
    # a node that is idle but never starts a job would hang the tests: try one
    if timeout 90 sbatch --wait --quiet --output=/dev/null --wrap true; then
      echo "slurm: node $HOST idle ($CPUS CPUs), a job ran"
      exit 0
    fi
    break
  fi
  sleep 1
done
echo "slurm: the node did not come up; logs in $STATE/log" >&2
tail -n 20 "$STATE"/log/*.out "$STATE"/log/*.log >&2 || true
exit 1
