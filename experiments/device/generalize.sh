#!/usr/bin/env bash
# The leave-one-family-out study (python -m experiments.generalize) on a GPU, one device call at a time: each call
# unpacks the carried training shards, restores what the calls before it brought back, runs the study until
# BUDGET (seconds of this script) and brings back, in $OUT:
#   state.tgz           every model's model.json, split.json, training curve and metrics, the eval records, the
#                       table and summary, the call logs (no checkpoints);
#   ckpt_<model>.tgz    the final EMA weights and configs (orbax, no optimiser state: ~5 MB) of each model whose
#                       training finished in this call ('+' in a model's name becomes '-').
# A partial training cannot travel (its optimiser state, ~21 MB, does not fit a call's 64 MiB with the data), so
# the study starts a model only where the longest training so far fits before the deadline.
#
# Here, once (the shards of every family, ~40 KB each packed; 240 shards ~10 MiB):
#   python -m experiments.generalize_data pack --data data/train_general --out .carry/gen_pack --shards-per-family 30
#   mkdir -p .carry/gen_state
# or, where data/train_general is not here (it is not tracked: a fresh checkout has none, and it took hours of this
# host's two cores), a first call with an empty .carry/gen_pack builds the pack on the machine's cores (below) and
# brings it back as gen_pack.tgz: `mkdir -p .carry && tar xzf gen_pack.tgz -C .carry`, then the calls as below.
# Each call (carry .carry/site312.tar.xz .carry/gen_pack .carry/gen_state):
#   SITE_TAR=.carry/site312.tar.xz bash experiments/device/generalize.sh
# After each call, keep the returned state.tgz with `python -m experiments.carry_state keep <returned state.tgz>`
# (its records into .carry/gen_state/state.tgz, its path sidecars merged into .carry/gen_paths, which stays here: a
# study's sidecars, ~1.7 MB a family, cannot travel), and put ckpt_all.tgz into .carry/gen_state while the 'all'
# model's records are incomplete (a held-out model's checkpoint only while its own are); nothing else need travel
# back. `python -m experiments.carry_state assemble --out DIR` puts records and sidecars together for the audit.
# ARGS replaces the study's arguments (default: gadget_panda's recipe, n = 1000); they must stay the same from call to
# call (model.json is checked), e.g.
#   ARGS="--mode finetune --init-from checkpoints/gadget_panda --steps 2000 --batch 128 --lr 2e-4 --n 1000" ...
# STUDY=scale runs experiments.studies.scale instead (the generalist's scale study, on the validation sets) with the
# same pack, unpacked once per point count of N_MAXES (default 1024 2048 4096) into ${DATA}_n<N>; its state is kept
# apart (STATE .carry/scale_state, GOUT /tmp/scale) and ARGS default to the study's own recipe.
# On a warm machine (GOUT already there from the call before) the carried state is not restored: the machine's copy is
# newer, and holds the optimiser state of a training cut by the deadline, which resumes.
set -u; T0=$SECONDS; BUDGET=${BUDGET:-570}; OUT=${OUT:-/tmp/out}
# shellcheck source=experiments/device/env.sh
source "$(dirname "$0")/env.sh"; device_src || exit 2
STUDY=${STUDY:-generalize}
case $STUDY in
    generalize) STATE=${STATE:-.carry/gen_state}; GOUT=${GOUT:-/tmp/generalize}; MODULE=experiments.generalize
        ARGS=${ARGS:---preset small --batch 512 --lr 7e-4 --steps 12000 --save-every 2000 --log-every 100 --n 1000 --query-batch 16} ;;
    scale) STATE=${STATE:-.carry/scale_state}; GOUT=${GOUT:-/tmp/scale}; MODULE=experiments.studies.scale; ARGS=${ARGS:-} ;;
    *) echo "STUDY=$STUDY: generalize or scale" >&2; exit 2 ;;
esac
PACK=${PACK:-.carry/gen_pack}; DATA=${DATA:-/tmp/gen_data}
unpack_to() {  # unpack_to FOLDER [--n-max N]
    JAX_PLATFORMS=cpu python3 -m experiments.generalize_data unpack --pack "$PACK" --out "$1" --workers "$(nproc)" \
        "${@:2}" >> "$L/unpack.log" 2>&1 || echo "unpack into $1 failed (see unpack.log)" | tee -a "$L/jobs.log"
}
warm=0; [ -d "$GOUT/models" ] && warm=1
mkdir -p "$OUT" "$GOUT/logs"
L=$GOUT/logs/call_$(date +%Y%m%d_%H%M%S); mkdir -p "$L"
device_env || exit 3
nvidia-smi -L > "$L/gpu.txt" 2>&1; nproc > "$L/nproc.txt"
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
if ! compgen -G "$PACK/*" > /dev/null; then
    # No pack carried: the first GEN_SHARDS shards of data/train_general's plan (docs/dataset_train_general.json's
    # command; the same arguments give the same shards, make_data's module doc), built on all cores but one and
    # resumed on a warm machine (RAW stays in /tmp), then GEN_PER_FAMILY shards of each family packed into $PACK
    # and brought back as $OUT/gen_pack.tgz. The study starts in the next call, which carries the pack.
    RAW=${RAW:-/tmp/gen_raw}
    GEN_ARGS=${GEN_ARGS:---num-scenes 110000 --shard-size 100 --families spheres:0.2,bin:0.1,shelf:0.1,tabletop:0.12,tabletop_under:0.12,crate:0.12,cage:0.12,bookshelf:0.12}
    # shellcheck disable=SC2086  # GEN_ARGS is a list of arguments
    JAX_PLATFORMS=cpu timeout "$(capped "${GEN_LIMIT:-480}")" python3 -m experiments.data.make_data --out "$RAW" \
        $GEN_ARGS --shards "${GEN_SHARDS:-0:240}" --workers "$(( $(nproc) > 1 ? $(nproc) - 1 : 1 ))" > "$L/make_data.log" 2>&1
    echo "make_data rc $? at $((SECONDS - T0)) s: $(ls "$RAW" | grep -c '^shard_') shards" | tee -a "$L/jobs.log"
    mkdir -p "$PACK"
    JAX_PLATFORMS=cpu python3 -m experiments.generalize_data pack --data "$RAW" --out "$PACK" \
        --shards-per-family "${GEN_PER_FAMILY:-24}" >> "$L/make_data.log" 2>&1 \
        && tar czf "$OUT/gen_pack.tgz" -C "$(dirname "$PACK")" "$(basename "$PACK")"
    echo "pack rc $? at $((SECONDS - T0)) s" | tee -a "$L/jobs.log"
    tar czf "$OUT/state.tgz" -C "$GOUT" logs
    ls -la "$OUT" | tee -a "$L/jobs.log"
    exit 0
fi
if [ $warm = 1 ]; then
    echo "warm machine: $GOUT kept, the carried state not restored" | tee -a "$L/jobs.log"
else
    for f in "$STATE"/*.tgz; do [ -e "$f" ] && tar xzf "$f" -C "$GOUT"; done
    echo "state restored at $((SECONDS - T0)) s: $(ls "$STATE" 2>/dev/null | tr '\n' ' ')" | tee -a "$L/jobs.log"
fi
if [ "$STUDY" = scale ]; then
    for n in ${N_MAXES:-1024 2048 4096}; do unpack_to "${DATA}_n$n" --n-max "$n"; done
    DATA="${DATA}_n{n_max}"  # the study's --data: one folder a point count
else
    unpack_to "$DATA"
fi
echo "unpack done at $((SECONDS - T0)) s" | tee -a "$L/jobs.log"
pack_state() {
    tar czf "$OUT/.state.tmp" -C "$GOUT" --exclude='*/train/checkpoints' . 2>/dev/null && mv -f "$OUT/.state.tmp" "$OUT/state.tgz"
}
( while sleep 60; do pack_state; done ) & sp=$!
trap 'kill $sp 2>/dev/null' EXIT
left=$((BUDGET - 60 - (SECONDS - T0)))  # the deadline leaves a minute for the last chunk's overrun and the packing
# shellcheck disable=SC2086  # ARGS is a list of arguments
timeout $((left + 40)) python3 -m "$MODULE" --data "$DATA" --out "$GOUT" --deadline-s "$left" $ARGS > "$L/$STUDY.log" 2>&1
echo "$STUDY rc $? at $((SECONDS - T0)) s" | tee -a "$L/jobs.log"
kill $sp 2>/dev/null
for run in "$GOUT"/models/*/train; do  # models trained in this call hold train_state; a restored one does not
    step=$(ls "$run/checkpoints" 2>/dev/null | grep -E '^[0-9]+$' | sort -n | tail -1)
    [ -n "$step" ] && [ -d "$run/checkpoints/$step/train_state" ] || continue
    grep -q "\"num_steps\": $step," "$run/checkpoints/$step/train_config/metadata" 2>/dev/null || continue  # finished only
    model=$(basename "$(dirname "$run")")
    tar czf "$OUT/ckpt_${model//+/-}.tgz" -C "$GOUT" --exclude=train_state "models/$model/train/checkpoints/$step"
done
pack_state
ls -la "$OUT" | tee -a "$L/jobs.log"
