#!/usr/bin/env bash
# One device call for the learned baselines on the full training set:
#   1. the expert set into DATA (/tmp/train): unpacked from PACK (default .carry/base_pack, carried: `python -m
#      experiments.generalize_data pack --data data/train --out .carry/base_pack`, 4.7 MiB), or where none is carried
#      (or its unpack fails) `make_data` with 10,000 sphere scenes (NUM_SCENES) on DW CPU workers (resumable
#      shards, so a second call on the same warm machine continues it; on 2026-12-25 it took 301 s of an H100 call,
#      180 s of them its CPU re-check);
#   2. each model of MODELS (default mpnet; dp3 also takes a name) trained on it with PRESET_<model> (or PRESET;
#      default: mpnet full, dp3 medium, DP3Config.medium's 3.0M parameters that fit a returned file) for
#      STEPS_<model> steps (default: the preset's), all at once on the one GPU, each capped at what is left of BUDGET and saving every SAVE_EVERY
#      steps (LOG_EVERY must divide it), so a cut leaves its last checkpoint;
#   3. $OUT/<model>.tgz: the run folder with the last checkpoint's EMA weights and configs only (no optimiser
#      state: a full MPNet's Adam moments alone are ~30 MB), metrics.csv, config.json; $OUT/data_card.tgz: the
#      dataset's card. Unpack <model>.tgz into checkpoints/<model>_panda_full/ and write its CARD.md.
# Logs: LOGDIR_RUN (results/device/baselines_<date>), in $OUT/logs.tgz. DP3's full preset (the published widths,
# 251M parameters, ~1 GB of EMA weights; 231k steps) fits neither a call's time nor a returned file (16 MiB), hence
# its medium preset here.
#
#   SITE_TAR=.carry/site312.tar.xz BUDGET=540 MODELS=mpnet bash experiments/device/baselines.sh   # carry .carry/base_pack
# MPNet and DP3 at once share the GPU: on 2026-12-25 (H100) they ran at 87 and 37 steps/s, so neither recipe
# (100,000 and 30,000 steps) fit one call; train one model a call.
#   DW=1 NUM_SCENES=4 SHARD=2 PRESET=tiny STEPS_mpnet=4 STEPS_dp3=4 SAVE_EVERY=2 LOG_EVERY=1 OUT=/tmp/o \
#       bash experiments/device/baselines.sh                          # a dry run on a CPU (~2 min)
set -u; T0=$SECONDS; BUDGET=${BUDGET:-540}; OUT=${OUT:-/tmp/out}
# shellcheck source=experiments/device/env.sh
source "$(dirname "$0")/env.sh"
L=${LOGDIR_RUN:-results/device/baselines_$(date +%F)}; DATA=${DATA:-/tmp/train}; RUNS=${RUNS:-/tmp/runs}
PACK=${PACK:-.carry/base_pack}
mkdir -p "$L" "$OUT" "$RUNS"
device_env || exit 3
nvidia-smi -L > "$L/gpu.txt" 2>&1; nproc > "$L/nproc.txt"
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
pack() {
    tar czf "$OUT/.l.tmp" "$L" 2>/dev/null && mv -f "$OUT/.l.tmp" "$OUT/logs.tgz"
    if [ -f "$DATA/dataset.json" ]; then tar czf "$OUT/data_card.tgz" -C "$DATA" dataset.json
    elif [ -f "$PACK/pack.json" ]; then tar czf "$OUT/data_card.tgz" -C "$PACK" pack.json; fi
    for m in ${MODELS:-mpnet}; do
        local run=$RUNS/$m last
        last=$(ls -1 "$run/checkpoints" 2>/dev/null | grep -E '^[0-9]+$' | sort -n | tail -1)
        [ -n "$last" ] || continue
        last=$run/checkpoints/$last
        local keep=() item
        for item in params_ema model_config train_config _CHECKPOINT_METADATA commit_success.txt; do
            [ -e "$last/$item" ] && keep+=("${last#"$run"/}/$item")
        done
        for item in metrics.csv config.json training_curve.png; do [ -e "$run/$item" ] && keep+=("$item"); done
        tar czf "$OUT/.$m.tmp" -C "$run" "${keep[@]}" && mv -f "$OUT/.$m.tmp" "$OUT/$m.tgz"
    done
}
trap pack EXIT
unpacked=0
if compgen -G "$PACK/shard_*.npz" > /dev/null; then
    # the expert set carried as a generalize_data pack (4.7 MiB; scenes regenerated and checked by their fingerprint)
    JAX_PLATFORMS=cpu python3 -m experiments.generalize_data unpack --pack "$PACK" --out "$DATA" --workers "$(nproc)" \
        > "$L/unpack.log" 2>&1 && unpacked=1
    echo "unpack of $PACK rc $((1 - unpacked)) at $((SECONDS - T0)) s" | tee -a "$L/jobs.log"
fi
if [ $unpacked = 0 ]; then
    JAX_PLATFORMS=cpu timeout $((BUDGET - 60)) python3 -m experiments.data.make_data --out "$DATA" --num-scenes "${NUM_SCENES:-10000}" \
        --shard-size "${SHARD:-100}" --workers "${DW:-13}" > "$L/make_data.log" 2>&1
    echo "make_data rc $? at $((SECONDS - T0)) s" | tee -a "$L/jobs.log"
fi
pids=()
for m in ${MODELS:-mpnet}; do
    left=$((BUDGET - 30 - (SECONDS - T0))); [ $left -gt 20 ] || break
    steps_var=STEPS_$m; steps=${!steps_var:-}
    preset_var=PRESET_$m; case $m in dp3) dflt=medium ;; *) dflt=full ;; esac; preset=${!preset_var:-${PRESET:-$dflt}}
    timeout $left python3 -m experiments.train --model "$m" --data "$DATA" --out "$RUNS/$m" --preset "$preset" \
        ${steps:+--steps "$steps"} --save-every "${SAVE_EVERY:-2000}" --log-every "${LOG_EVERY:-100}" --no-progress > "$L/train_$m.log" 2>&1 &
    pids+=("$m:$!")
done
for p in "${pids[@]}"; do
    wait "${p#*:}"; echo "train ${p%%:*} rc $? at $((SECONDS - T0)) s" | tee -a "$L/jobs.log"
done
trap - EXIT; pack
ls -la "$OUT"
