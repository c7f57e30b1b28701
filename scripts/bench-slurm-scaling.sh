#!/usr/bin/env bash
# Benchmark (never a test): how a sweep's wall time falls with the number of SLURM
# nodes. Starts a cluster of several slurmd on this host (scripts/slurm-local.sh
# --nodes), runs the bundled analysis locally into one scratch store per node count,
# then adds a sweep of simulations and times `run --executor slurm` over partition nK
# (the first K nodes, one CPU each), against the local executor on the same work.
#   scripts/bench-slurm-scaling.sh [--nodes "1 2 4"] [--sweep 16] [--bin PATH]
# Each node count is timed twice: with SLURM's default scheduler parameters (a batch
# job may wait up to 3 s to start, batch_sched_delay) and with batch_sched_delay=0.
# Several slurmd on one host share its cores: past the host's core count the nodes
# are not independent machines, and the figures say so.
#   scripts/bench-slurm-scaling.sh --modes [--sweep 100]
# Instead: the sweep's 2N simulations alone (both models) on all the nodes with
# batch_sched_delay=0, as one job each, as job arrays (--array), and as arrays of
# batches (--array --batch 4): the wall time per simulation of each.
set -euo pipefail
cd "$(dirname "$0")/.."
NODE_COUNTS="1 2 4"
SWEEP=16
MODES=0
BIN=${CARGO_TARGET_DIR:-target}/release/wheelrail
while [[ $# -gt 0 ]]; do
  case "$1" in
    --nodes) NODE_COUNTS=$2; shift ;;
    --sweep) SWEEP=$2; shift ;;
    --bin) BIN=$2; shift ;;
    --modes) MODES=1 ;;
    *) echo "usage: $0 [--nodes \"1 2 4\"] [--sweep N] [--bin PATH] [--modes]" >&2; exit 2 ;;
  esac
  shift
done
[[ -x "$BIN" ]] || { echo "no binary at $BIN: cargo build --release first" >&2; exit 2; }
BIN=$(realpath "$BIN")
MAX=0
for k in $NODE_COUNTS; do ((k > MAX)) && MAX=$k; done

# the store must be on a path every node sees: here, this host's disk
WORK=${BENCH_DIR:-/tmp/wheelrail-bench-slurm}
rm -rf "$WORK" && mkdir -p "$WORK/base" "$WORK/sweep"
DATA=$(realpath data)
cp pipeline.yaml "$WORK/base/"
# the sweep: SWEEP friction coefficients, forward at 2.0 m/s, simulated only
VALUES=$(python3 -c "print(', '.join(f'{0.2 + 0.2 * i / max(1, $SWEEP - 1):.4f}' for i in range($SWEEP)))")
awk -v entry="  - {matrix: {direction: [forward], mean_speed_m_s: [2.0], vehicle.friction_coefficient: [$VALUES]}, id: bench}" '
  { print } /^  - \{id: exp6,/ { print entry }' pipeline.yaml >"$WORK/sweep/pipeline.yaml"
grep -q "id: bench}" "$WORK/sweep/pipeline.yaml" || { echo "could not add the sweep to pipeline.yaml" >&2; exit 1; }

seconds() { python3 -c "import time; print(f'{time.time():.3f}')"; }
row() { printf '%-48s %8s s\n' "$1" "$2"; }

if ((MODES)); then
  bash scripts/slurm-local.sh start --nodes "$MAX" --scheduler-parameters batch_sched_delay=0 >/dev/null
  # the sweep's upstream, locally; then only the simulations go to SLURM
  "$BIN" -C "$WORK/sweep" --data "$DATA" --store "$WORK/modes-base" run -q simulation@exp1 >/dev/null
  sims=$((2 * SWEEP))
  echo "$sims simulations (the sweep's $SWEEP entries, both models) on $MAX node(s), batch_sched_delay=0"
  for mode in "one job each:" "job arrays (--array):--array" "arrays of batches (--array --batch 4):--array --batch 4"; do
    rm -rf "$WORK/modes" && cp -a "$WORK/modes-base" "$WORK/modes"
    t0=$(seconds)
    # shellcheck disable=SC2086
    "$BIN" -C "$WORK/sweep" --data "$DATA" --store "$WORK/modes" run -q --executor slurm --partition all --max-jobs 64 ${mode#*:} simulation simulation_3d >/dev/null
    t1=$(seconds)
    printf '%-48s %8s s, %s s per simulation\n' "${mode%%:*}" "$(python3 -c "print(f'{$t1 - $t0:.1f}')")" "$(python3 -c "print(f'{($t1 - $t0) / $sims:.3f}')")"
  done
  exit 0
fi
echo
echo "sweep of $SWEEP simulations (forward, 2.0 m/s, friction 0.20..0.40), then simulation_summary, sensitivity, report"
echo "host: $(nproc) cores; nodes are slurmd on this host, one CPU each"
prepare() { # a store holding the bundled analysis, run locally
  "$BIN" -C "$WORK/base" --data "$DATA" --store "$1" run -q >/dev/null
}
prepare "$WORK/store-local"
t0=$(seconds)
"$BIN" -C "$WORK/sweep" --data "$DATA" --store "$WORK/store-local" run -q >/dev/null
t1=$(seconds)
row "local executor (--jobs $(nproc))" "$(python3 -c "print(f'{$t1 - $t0:.1f}')")"
for sched in default batch_sched_delay=0; do
  if [[ $sched == default ]]; then
    bash scripts/slurm-local.sh start --nodes "$MAX" >/dev/null
  else
    bash scripts/slurm-local.sh start --nodes "$MAX" --scheduler-parameters "$sched" >/dev/null
  fi
  for k in $NODE_COUNTS; do
    prepare "$WORK/store-$k"
    t0=$(seconds)
    "$BIN" -C "$WORK/sweep" --data "$DATA" --store "$WORK/store-$k" run -q --executor slurm --partition "n$k" --max-jobs "$((2 * k))" >/dev/null
    t1=$(seconds)
    row "slurm ($sched), $k node(s)" "$(python3 -c "print(f'{$t1 - $t0:.1f}')")"
    if ! cmp -s "$WORK/store-local/pipeline.lock" "$WORK/store-$k/pipeline.lock"; then
      echo "  the lock differs from the local executor's" >&2
      exit 1
    fi
    rm -rf "$WORK/store-$k"
  done
done
echo "(every lock byte-identical to the local executor's)"
