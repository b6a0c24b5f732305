#!/usr/bin/env bash
# The GPU pipeline that made the shipped checkpoints (2026-12-14, commit 0e9ed04; one device machine, ~26 min): train GADGET and the MPD prior on the full
# dataset, sweep the guidance on the validation sets, bench on the GPU, then the Table-1 evaluation.
#
#   bash experiments/device/pipeline.sh start        # (WHEELS: install offline wheels), launch the pipeline (setsid)
#   bash experiments/device/pipeline.sh collect SEC  # wait up to SEC s (or until done), snapshot to $OUT
#
# Environment: the installed one by default (pip install -e ".[cuda]"). Offline wheels (experiments/device/env.sh):
# WHEELS="<folders>" with `start` installs them into /tmp/gj/site, LATE_WHEELS="<folders>" with `collect` into
# /tmp/gj/site2 (e.g. WHEELS=.carry/whl for MuJoCo at the first call and LATE_WHEELS=.carry/whl2 for OMPL at the
# second, when one call may not carry both). The OMPL stages wait until ompl imports.
# Input: STRIP (default .carry/strip): the training shards without voxels (`make_data --strip-to`).
# Everything runs in a private copy of the checkout (/tmp/gj/repo), so a re-sync of the working tree
# between calls cannot touch it; results go to /tmp/gj/repo/{results,checkpoints}.
# Stages write `stage_<name>.done` markers; a deadline (DEADLINE_S after start) stops the evaluation.
set -u
G=/tmp/gj
R=$G/repo
DEADLINE_S=${DEADLINE_S:-1380}
# knobs for a local smoke run of the same script (defaults: the real run)
STEPS_G=${STEPS_G:-12000}; STEPS_M=${STEPS_M:-6000}; BATCH=${BATCH:-512}; OMPL_N=${OMPL_N:-1000}
SWEEP_GRID=${SWEEP_GRID:-experiments/sweeps/grid.json}; SWEEP_N=${SWEEP_N:-20}; ROUNDS=${ROUNDS:-100 250 500 1000}
BENCH_PROBLEMS=${BENCH_PROBLEMS:-100}; WORKERS=${WORKERS:-10}; STRIP=${STRIP:-.carry/strip}; SKIP_BENCH=${SKIP_BENCH:-}

snapshot() {
    local out=${OUT:-/tmp/out}
    mkdir -p "$out"
    (cd "$R" && tar czf "$out/snap.tgz" --exclude='*/train_state' --exclude='runs' results checkpoints/gadget_panda \
        checkpoints/mpd_panda logs 2>/dev/null)
    cp "$G/pipeline.log" "$out/pipeline.log" 2>/dev/null
    ls -la "$out"
}

export_ckpt() {  # export_ckpt RUN_DIR DEST: the last step's EMA weights + configs, curve, CSV
    local run=$1 dest=$2 step
    step=$(ls "$run/checkpoints" | grep -E '^[0-9]+$' | sort -n | tail -1)
    rm -rf "$dest.tmp" && mkdir -p "$dest.tmp/checkpoints/$step"
    for f in params_ema model_config train_config _CHECKPOINT_METADATA commit_success.txt; do
        [ -e "$run/checkpoints/$step/$f" ] && cp -r "$run/checkpoints/$step/$f" "$dest.tmp/checkpoints/$step/"
    done
    cp "$run"/metrics.csv "$run"/training_curve.png "$run"/config.json "$dest.tmp/" 2>/dev/null
    rm -rf "$dest" && mv "$dest.tmp" "$dest"
}

wait_ompl() {  # until the second call's ompl wheel is installed (at most 20 min)
    for _ in $(seq 1 240); do
        python3 -c "import ompl" 2>/dev/null && return 0
        sleep 5
    done
    echo "ompl never arrived" >&2
    return 1
}

pipeline() {
    local t0=$SECONDS
    cd "$R" || exit 1
    export PYTHONPATH=$G/site:$G/site2:$R PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
    mkdir -p logs results/device
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > logs/gpu.txt 2>&1
    lscpu > logs/lscpu.txt 2>&1
    python3 -c "import jax, flax, optax, mujoco; print(jax.__version__, flax.__version__, optax.__version__, mujoco.__version__, jax.devices())" > logs/versions.txt 2>&1
    # data: the carried shards, voxels recomputed (analytic, deterministic)
    mkdir -p data/train && cp $STRIP/* data/train/
    python3 -m experiments.data.make_data --out data/train --restore-voxels --workers 14 > logs/restore.log 2>&1
    touch $G/stage_data.done
    # OMPL baselines on 10 CPU cores, while the GPU trains
    (wait_ompl; python3 -m experiments.eval --robot panda --env all --method birrt,bitstar --n $OMPL_N --workers $WORKERS --no-plot \
        --quiet > logs/eval_ompl.log 2>&1; touch $G/stage_ompl.done) &
    # GADGET and the MPD prior (no scene conditioning), both on the GPU at once
    python3 -m experiments.train --data data/train --out runs/gadget_panda --preset small --batch $BATCH --lr 7e-4 \
        --steps $STEPS_G --save-every 2000 --log-every 100 --no-progress > logs/train_gadget.log 2>&1 &
    local tg=$!
    python3 -m experiments.train --data data/train --out runs/mpd_panda --preset small --batch $BATCH --lr 7e-4 \
        --steps $STEPS_M --save-every 2000 --log-every 100 --no-scene --p-drop 0 --no-progress > logs/train_mpd.log 2>&1 &
    local tm=$!
    wait $tg && export_ckpt runs/gadget_panda checkpoints/gadget_panda && touch $G/stage_train.done
    echo "gadget trained at $((SECONDS - t0)) s"
    # guidance sweep on the validation sets (never the test sets)
    python3 -m experiments.studies.sweep_guidance --configs $SWEEP_GRID --valsets data/valsets --n $SWEEP_N \
        --out results/sweeps/grid > logs/sweep.log 2>&1 && touch $G/stage_sweep.done
    echo "sweep done at $((SECONDS - t0)) s"
    wait $tm && export_ckpt runs/mpd_panda checkpoints/mpd_panda && touch $G/stage_mpd.done
    # no sweep result (it failed): the paper's configuration, CBF at every one of the K steps
    [ -f results/sweeps/grid/best.json ] || { mkdir -p results/sweeps/grid; echo '{"tag": "fallback_paper", "settings": {"steps": 100}}' > results/sweeps/grid/best.json; }
    # GPU benchmarks (nothing else on the GPU now; OMPL may still hold CPU cores: recorded in the log)
    ls $G/stage_ompl.done > logs/ompl_state_at_bench.txt 2>&1
    [ -n "$SKIP_BENCH" ] || {
    wait_ompl
    timeout 200 python3 -m experiments.bench.sampler --num-problems $BENCH_PROBLEMS --settings results/sweeps/grid/best.json --out results/device/bench_sampler_gpu.json \
        > logs/bench_sampler.log 2>&1
    timeout 120 python3 -m experiments.bench.train --presets small full --batch 256 --steps 20 \
        > logs/bench_train.log 2>&1
    timeout 240 python3 -m experiments.bench --only fk,check --mjx --out results/device/bench_gpu.json \
        > logs/bench.log 2>&1
    }
    echo "benches done at $((SECONDS - t0)) s"
    # Table 1, diffusion methods on the GPU, in rounds so that every method has the same problems done
    local left
    for n in $ROUNDS; do
        left=$((DEADLINE_S - (SECONDS - t0)))
        [ $left -gt 30 ] || break
        timeout $left python3 -m experiments.eval --robot panda --env all --method gadget,gadget_nocbf,mpd --n $n \
            --settings results/sweeps/grid/best.json --no-plot --quiet >> logs/eval_diffusion.log 2>&1
        echo "eval round n=$n ended at $((SECONDS - t0)) s (rc $?)"
    done
    wait
    python3 -m experiments.eval --robot panda --env all --method gadget,gadget_nocbf,mpd,birrt,bitstar --n 1000 \
        --settings results/sweeps/grid/best.json --aggregate-only > logs/aggregate.log 2>&1
    touch $G/stage_all.done
    echo "pipeline done at $((SECONDS - t0)) s"
}

case "${1:-}" in
start)
    rm -rf $G && mkdir -p $G/site
    # shellcheck source=experiments/device/env.sh
    source "$(dirname "$0")/env.sh"
    # shellcheck disable=SC2086  # WHEELS is a list of folders
    [ -z "${WHEELS:-}" ] || install_wheels $G/site $WHEELS || exit 1
    mkdir -p $R && tar cf - --exclude=./.venv --exclude=./.whl --exclude='./data/train*' . | (cd $R && tar xf -)
    setsid nohup bash "$0" run > $G/pipeline.log 2>&1 < /dev/null &
    echo "pipeline started"
    ;;
run)
    pipeline
    ;;
collect)
    if [ -n "${LATE_WHEELS:-}" ] && [ ! -d $G/site2 ]; then
        # shellcheck source=experiments/device/env.sh
        source "$(dirname "$0")/env.sh"
        # shellcheck disable=SC2086  # LATE_WHEELS is a list of folders
        install_wheels $G/site2.tmp $LATE_WHEELS && mv $G/site2.tmp $G/site2 && echo "installed $LATE_WHEELS"
    fi
    limit=${2:-540}
    for _ in $(seq 1 "$limit"); do
        [ -f $G/stage_all.done ] && break
        sleep 1
    done
    ls $G; tail -5 $G/pipeline.log; tail -3 $R/logs/*.log 2>/dev/null | tail -60
    snapshot
    ;;
*)
    echo "usage: $0 start | collect SEC" >&2
    exit 2
    ;;
esac
