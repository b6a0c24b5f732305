#!/usr/bin/env bash
# One device call (foreground, ends by DEADLINE_S): the guidance sweep on the validation sets
# (experiments/sweeps/grid.json into results/sweeps/grid; settings already there resume, only new ones run), then
# the GPU latency bench (experiments.bench.sampler, 100 test problems, the sweep's best setting and
# two respaced ones, RRTConnect on the same problems). Results and logs go to $OUT/snap.tgz.
#
#   bash experiments/device/tune.sh      # installed environment; WHEELS="<folders>" installs offline wheels first (device_env.sh)
set -u
DEADLINE_S=${DEADLINE_S:-560}
SWEEP_UNTIL=${SWEEP_UNTIL:-330}
OUT=${OUT:-/tmp/out}
t0=$SECONDS
# shellcheck source=experiments/device/env.sh
source "$(dirname "$0")/env.sh"
device_env || exit $?
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}  # later rounds reuse compiled code
SWEEP_OUT=${SWEEP_OUT:-results/sweeps/grid}
mkdir -p logs results/device "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > logs/gpu.txt 2>&1
snapshot() { tar czf "$OUT/snap.tgz" "$SWEEP_OUT" results/device logs 2>/dev/null; }

timeout $SWEEP_UNTIL python3 -m experiments.studies.sweep_guidance --configs experiments/sweeps/grid.json --n 20 \
    --out "$SWEEP_OUT" > logs/sweep.log 2>&1
echo "sweep ended at $((SECONDS - t0)) s (rc $?)" | tee -a logs/sweep.log
snapshot
extra=()
for tag in k25_last5_it3 k10_last5_it3; do
    f=$SWEEP_OUT/$tag/summary_panda.json
    [ -f "$f" ] && extra+=(--settings "$f")
done
left=$((DEADLINE_S - 20 - (SECONDS - t0)))
[ $left -gt 30 ] && timeout $left python3 -m experiments.bench.sampler --num-problems 100 \
    --settings "$SWEEP_OUT/best.json" "${extra[@]}" --out results/device/bench_sampler_gpu.json \
    > logs/bench_sampler.json 2> logs/bench_sampler.log
echo "bench_sampler ended at $((SECONDS - t0)) s (rc $?)" | tee -a logs/bench_sampler.log
snapshot
ls -la "$OUT"
