#!/usr/bin/env bash
# One device call (foreground, ends by DEADLINE_S): Table 1 on the GPU with the committed checkpoints
# and the recommended setting (SETTINGS, default experiments/presets/default.json: CFG weight 0), the OMPL baselines on the machine's CPU cores at
# the same time, then (BENCH=1) the GPU latency bench alone (BENCH_ALL=1: also training, FK, check). Results and logs go to $OUT/snap.tgz.
# Diffusion problems from index TIMED_FIRST on run QUERY_BATCH queries per call (eval --query-batch:
# throughput; T comes from the first TIMED_FIRST, run one at a time); if a batched round fails at
# once (e.g. out of memory) the rest runs one query at a time.
#
#   bash experiments/device/eval.sh      # in an installed environment (pip install -e ".[cuda]")
#   WHEELS=".carry/whl .carry/whl2" bash experiments/device/eval.sh   # or install offline wheels first (device_env.sh)
#
# Rounds of increasing n keep every method on the same first-n problems if the deadline cuts a round.
# ROBOTS (default panda): the Panda runs every family with gadget,gadget_nocbf,mpd and birrt,bitstar; the
# zero-shot arms (gen3_7dof gen3_6dof ur5) run their spheres test set with gadget and birrt, the arms of one
# round one after another. EVAL_OUT (default results/eval): where the records go (another preset needs its
# own folder); OMPL=0 skips the planners (their rounds pass --restart-stale: records of an older planner
# configuration, e.g. the state-by-state motion checks before 806a8e0, move aside and the baselines run again);
# LOGDIR (default logs); SNAP: what $OUT/snap.tgz holds (default
# "$EVAL_OUT results/device $LOGDIR").
#
#   ROBOTS="gen3_7dof gen3_6dof ur5" LOGDIR=logs_arms bash experiments/device/eval.sh
set -u
DEADLINE_S=${DEADLINE_S:-540}
EVAL_UNTIL=${EVAL_UNTIL:-380}   # the diffusion rounds stop starting new problems here; benches follow
ROUNDS=${ROUNDS:-100 400 1000}
QUERY_BATCH=${QUERY_BATCH:-16}
TIMED_FIRST=${TIMED_FIRST:-100}
SETTINGS=${SETTINGS:-experiments/presets/default.json}
BENCH=${BENCH:-1}            # BENCH_SETTINGS (default: SETTINGS, fast25, fast10), BENCH_PROBLEMS (100), BENCH_OMPL_LIMIT (1 s), BENCH_CHECK (all)
WORKERS=${WORKERS:-12}
ROBOTS=${ROBOTS:-panda}
EVAL_OUT=${EVAL_OUT:-results/eval}
OMPL=${OMPL:-1}
LOGDIR=${LOGDIR:-logs}
SNAP=${SNAP:-"$EVAL_OUT results/device $LOGDIR"}
OUT=${OUT:-/tmp/out}
t0=$SECONDS
# shellcheck source=experiments/device/env.sh
source "$(dirname "$0")/env.sh"
device_env || exit $?
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}  # later rounds reuse compiled code
mkdir -p "$LOGDIR" "$EVAL_OUT" results/device "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$LOGDIR/gpu.txt" 2>&1
lscpu > "$LOGDIR/lscpu.txt" 2>&1

snapshot() {
    # shellcheck disable=SC2086  # SNAP is a list of paths
    tar czf "$OUT/.snap.tmp" $SNAP 2>/dev/null; mv -f "$OUT/.snap.tmp" "$OUT/snap.tgz"
}
# a snapshot every SNAP_EVERY s as well: a call cut short by the device's own limit (less device time
# left than DEADLINE_S) keeps the records up to the last one (a torn last record line is dropped on resume)
( while sleep "${SNAP_EVERY:-45}"; do snapshot; done ) &
snapper=$!
trap 'kill $snapper 2>/dev/null' EXIT
# the Panda: all three families and every baseline; another arm: its spheres test set, GADGET and Bi-RRT
# (PANDA_ENVS, PANDA_DIFF, PANDA_OMPL override the Panda's: e.g. the everyday task families with recovery,
#  PANDA_ENVS=everyday PANDA_DIFF=gadget,gadget_recover PANDA_OMPL=birrt EVAL_OUT=results/everyday/test)
envs() { [ "$1" = panda ] && echo "${PANDA_ENVS:-all}" || echo spheres; }
diff_methods() { [ "$1" = panda ] && echo "${PANDA_DIFF:-gadget,gadget_nocbf,mpd}" || echo gadget; }
ompl_methods() { [ "$1" = panda ] && echo "${PANDA_OMPL:-birrt,bitstar}" || echo birrt; }

# OMPL baselines on the CPU cores (background, own rounds, killed at the deadline)
(
    [ "$OMPL" = 1 ] || exit 0
    for n in $ROUNDS; do
        for robot in $ROBOTS; do
            JAX_PLATFORMS=cpu python3 -m experiments.eval --robot "$robot" --env "$(envs "$robot")" \
                --method "$(ompl_methods "$robot")" --n "$n" --workers "$WORKERS" --out "$EVAL_OUT" \
                --restart-stale --no-plot --quiet >> "$LOGDIR/eval_ompl.log" 2>&1 &
            echo $! > "$LOGDIR/.ompl_eval.pid"  # this script stops its own eval (and its workers) by id, never by name
            wait $!
            echo "ompl round $robot n=$n ended at $((SECONDS - t0)) s" >> "$LOGDIR/eval_ompl.log"
        done
    done
) &
ompl=$!

qb=$QUERY_BATCH
for n in $ROUNDS; do
    for robot in $ROBOTS; do
        left=$((EVAL_UNTIL - (SECONDS - t0)))
        [ $left -gt 20 ] || break 2
        ts=$SECONDS
        timeout $left python3 -m experiments.eval --robot "$robot" --env "$(envs "$robot")" --method "$(diff_methods "$robot")" \
            --n "$n" --settings "$SETTINGS" --query-batch $qb --timed-first $TIMED_FIRST --out "$EVAL_OUT" --no-plot --quiet \
            >> "$LOGDIR/eval_diffusion.log" 2>&1
        rc=$?
        echo "diffusion round $robot n=$n (query batch $qb) ended at $((SECONDS - t0)) s (rc $rc)" | tee -a "$LOGDIR/eval_diffusion.log"
        if [ $rc -ne 0 ] && [ $rc -ne 124 ] && [ $qb -gt 1 ] && [ $((SECONDS - ts)) -lt 240 ]; then
            qb=1; echo "batched round failed: one query at a time from now on" | tee -a "$LOGDIR/eval_diffusion.log"
        fi
        snapshot
    done
done

# the benches run alone: the OMPL workers stop here (they resume in the next call)
kill $ompl 2>/dev/null
if [ -f "$LOGDIR/.ompl_eval.pid" ]; then
    pid=$(cat "$LOGDIR/.ompl_eval.pid")
    pkill -P "$pid" 2>/dev/null; kill "$pid" 2>/dev/null  # its worker processes, then itself
    rm -f "$LOGDIR/.ompl_eval.pid"
fi
sleep 2
snapshot
[ "$BENCH" = 1 ] || { ls -la "$OUT"; exit 0; }
left=$((DEADLINE_S - 15 - (SECONDS - t0)))
bset=()
for f in ${BENCH_SETTINGS:-$SETTINGS experiments/presets/fast25.json experiments/presets/fast10.json}; do
    bset+=(--settings "$f")
done
# BENCH_CHECK: one or more check modes, each a bench of its own (the first writes $BENCH_NAME.json,
# the others ${BENCH_NAME}_<mode>.json), e.g. BENCH_CHECK="all device" to compare the check's cost;
# BENCH_OMPL_LIMIT=0 leaves out the RRTConnect baseline (about 1 s a problem)
BENCH_NAME=${BENCH_NAME:-bench_sampler_gpu}
for mode in ${BENCH_CHECK:-all}; do
    left=$((DEADLINE_S - 15 - (SECONDS - t0)))
    suffix=""; [ -n "${first_mode:-}" ] && suffix="_$mode"; first_mode=$mode
    [ $left -gt 30 ] && timeout $left python3 -m experiments.bench.sampler --num-problems ${BENCH_PROBLEMS:-100} \
        "${bset[@]}" --ompl-time-limit ${BENCH_OMPL_LIMIT:-1} --check "$mode" --out "results/device/$BENCH_NAME$suffix.json" \
        > "$LOGDIR/bench_sampler$suffix.json" 2>> "$LOGDIR/bench_sampler.log"
    echo "bench_sampler (check $mode) ended at $((SECONDS - t0)) s" | tee -a "$LOGDIR/bench_sampler.log"
    snapshot
done
[ -n "${BENCH_ALL:-}" ] || { ls -la "$OUT"; exit 0; }
left=$((DEADLINE_S - 75 - (SECONDS - t0)))
[ $left -gt 20 ] && timeout $left python3 -m experiments.bench.train --presets small --batch 256 --steps 30 \
    > "$LOGDIR/bench_train.log" 2>&1
echo "bench_train ended at $((SECONDS - t0)) s" | tee -a "$LOGDIR/bench_train.log"
left=$((DEADLINE_S - 15 - (SECONDS - t0)))
[ $left -gt 30 ] && timeout $left python3 -m experiments.bench --only fk,check --mjx \
    --out results/device/bench_gpu.json > "$LOGDIR/bench.log" 2>&1
echo "bench ended at $((SECONDS - t0)) s" | tee -a "$LOGDIR/bench.log"
snapshot
ls -la "$OUT"
