#!/usr/bin/env bash
# One device call (foreground, ends by DEADLINE_S): Table 1 on the GPU with the committed checkpoints
# and the recommended setting (SETTINGS, default experiments/presets/default.json: CFG weight 0), the OMPL baselines on the machine's CPU cores at
# the same time, then (BENCH=1) the GPU latency bench alone (BENCH_ALL=1: also training, FK, check). Results and logs go to $OUT/snap.tgz.
# Diffusion problems from index TIMED_FIRST on run QUERY_BATCH queries per call (eval --query-batch:
# throughput; T comes from the first TIMED_FIRST, run one at a time); if a batched round fails at
# once (e.g. out of memory) the rest runs one query at a time.
#
#   bash experiments/device_eval.sh      # carry .carry/whl (mujoco, mujoco-core, mujoco-mjx, trimesh) and .carry/whl2 (ompl)
#
# Rounds of increasing n keep every method on the same first-n problems if the deadline cuts a round.
set -u
DEADLINE_S=${DEADLINE_S:-540}
EVAL_UNTIL=${EVAL_UNTIL:-380}   # the diffusion rounds stop starting new problems here; benches follow
ROUNDS=${ROUNDS:-100 400 1000}
QUERY_BATCH=${QUERY_BATCH:-16}
TIMED_FIRST=${TIMED_FIRST:-100}
SETTINGS=${SETTINGS:-experiments/presets/default.json}
BENCH=${BENCH:-1}            # BENCH_SETTINGS (default: SETTINGS, fast25, fast10), BENCH_PROBLEMS (100), BENCH_OMPL_LIMIT (1 s), BENCH_CHECK (all)
WORKERS=${WORKERS:-12}
OUT=${OUT:-/tmp/out}
t0=$SECONDS
[ -n "${SKIP_INSTALL:-}" ] || python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site \
    .carry/whl/*.whl .carry/whl2/*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}  # later rounds reuse compiled code
# fail fast (non-zero) when the carried wheels do not import (e.g. a dependency missing on the machine)
python3 -c "import gadget_jax.robot, gadget_jax.collision, experiments.eval, ompl" || { echo "import check failed: see above" >&2; exit 3; }
mkdir -p logs results/device "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > logs/gpu.txt 2>&1
lscpu > logs/lscpu.txt 2>&1

snapshot() {
    tar czf "$OUT/snap.tgz" results/eval results/device logs 2>/dev/null
}

# OMPL baselines on the CPU cores (background, own rounds, killed at the deadline)
(
    for n in $ROUNDS; do
        JAX_PLATFORMS=cpu python3 -m experiments.eval --robot panda --env all --method birrt,bitstar --n "$n" --workers "$WORKERS" \
            --no-plot --quiet >> logs/eval_ompl.log 2>&1
        echo "ompl round n=$n ended at $((SECONDS - t0)) s" >> logs/eval_ompl.log
    done
) &
ompl=$!

qb=$QUERY_BATCH
for n in $ROUNDS; do
    left=$((EVAL_UNTIL - (SECONDS - t0)))
    [ $left -gt 20 ] || break
    ts=$SECONDS
    timeout $left python3 -m experiments.eval --robot panda --env all --method gadget,gadget_nocbf,mpd --n "$n" \
        --settings "$SETTINGS" --query-batch $qb --timed-first $TIMED_FIRST --no-plot --quiet \
        >> logs/eval_diffusion.log 2>&1
    rc=$?
    echo "diffusion round n=$n (query batch $qb) ended at $((SECONDS - t0)) s (rc $rc)" | tee -a logs/eval_diffusion.log
    if [ $rc -ne 0 ] && [ $rc -ne 124 ] && [ $qb -gt 1 ] && [ $((SECONDS - ts)) -lt 240 ]; then
        qb=1; echo "batched round failed: one query at a time from now on" | tee -a logs/eval_diffusion.log
    fi
    snapshot
done

# the benches run alone: the OMPL workers stop here (they resume in the next call)
kill $ompl 2>/dev/null; pkill -f "experiments.eval" 2>/dev/null
sleep 2
snapshot
[ "$BENCH" = 1 ] || { ls -la "$OUT"; exit 0; }
left=$((DEADLINE_S - 15 - (SECONDS - t0)))
bset=()
for f in ${BENCH_SETTINGS:-$SETTINGS experiments/presets/fast25.json experiments/presets/fast10.json}; do
    bset+=(--settings "$f")
done
# BENCH_CHECK: one or more check modes, each a bench of its own (the first writes bench_sampler_gpu.json,
# the others bench_sampler_gpu_<mode>.json), e.g. BENCH_CHECK="all device" to compare the check's cost
for mode in ${BENCH_CHECK:-all}; do
    left=$((DEADLINE_S - 15 - (SECONDS - t0)))
    suffix=""; [ -n "${first_mode:-}" ] && suffix="_$mode"; first_mode=$mode
    [ $left -gt 30 ] && timeout $left python3 -m experiments.bench_sampler --num-problems ${BENCH_PROBLEMS:-100} \
        "${bset[@]}" --ompl-time-limit ${BENCH_OMPL_LIMIT:-1} --check "$mode" --out "results/device/bench_sampler_gpu$suffix.json" \
        > "logs/bench_sampler$suffix.json" 2>> logs/bench_sampler.log
    echo "bench_sampler (check $mode) ended at $((SECONDS - t0)) s" | tee -a logs/bench_sampler.log
    snapshot
done
[ -n "${BENCH_ALL:-}" ] || { ls -la "$OUT"; exit 0; }
left=$((DEADLINE_S - 75 - (SECONDS - t0)))
[ $left -gt 20 ] && timeout $left python3 -m experiments.bench_train --presets small --batch 256 --steps 30 \
    > logs/bench_train.log 2>&1
echo "bench_train ended at $((SECONDS - t0)) s" | tee -a logs/bench_train.log
left=$((DEADLINE_S - 15 - (SECONDS - t0)))
[ $left -gt 30 ] && timeout $left python3 -m experiments.bench --only fk,check --mjx \
    --out results/device/bench_gpu.json > logs/bench.log 2>&1
echo "bench ended at $((SECONDS - t0)) s" | tee -a logs/bench.log
snapshot
ls -la "$OUT"
