#!/usr/bin/env bash
# Generalist model, stage 2 (the next call on the same warm machine as device_generalist_data.sh): train on the
# mixed shards in /tmp/mixed (STEPS, small preset, batch 512), then experiments.studies.model_choice (pure GADGET with the new
# model, the shipped gadget_panda and gadget_panda with --n-max 2048) on every validation set into MC_OUT
# (default results/model_choice_gpu; the CPU's records are in results/model_choice).
#
#   WHEELS=".carry/whl .carry/whl2" BUDGET=390 bash experiments/device/generalist_train.sh
set -u; T0=$SECONDS; BUDGET=${BUDGET:-420}; STEPS=${STEPS:-8000}
# shellcheck source=experiments/device/env.sh
source "$(dirname "$0")/env.sh"; device_src || exit 2  # SRC_TAR: a committed snapshot instead of the checkout
L=${LOGDIR_RUN:-results/device/mixed_$(date +%F)}; mkdir -p "$L" "$OUT"
device_env || exit 3  # WHEELS="<folders>": offline wheels first (device_env.sh)
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
ls /tmp/mixed | wc -l > "$L/mixed_files.txt"
timeout "${TRAIN_LIMIT:-230}" python3 -m experiments.train --data /tmp/mixed --out /tmp/gadget_mixed --preset small --batch 512 \
    --lr 7e-4 --steps "$STEPS" --save-every 2000 --log-every 100 --no-progress > "$L/train.log" 2>&1
echo "train rc $? at $((SECONDS - T0)) s" >> "$L/train.log"
tar czf "$OUT/gadget_mixed.tgz" -C /tmp gadget_mixed
ln -sfn /tmp/gadget_mixed checkpoints/gadget_mixed  # experiments.studies.model_choice's gadget_mixed
MC=${MC_OUT:-results/model_choice_gpu}
SNAP_NAME=val.tgz; snapshots "$MC" "$L"
left=$((BUDGET - 20 - (SECONDS - T0)))  # one process: the sampler compiles once per model (records resume)
[ $left -gt 10 ] && timeout $left python3 -m experiments.studies.model_choice --models gadget_mixed,gadget_panda,gadget_panda_n2048 \
    --n 50 --out "$MC" > "$L/val_eval.log" 2>&1
echo "model_choice rc $? at $((SECONDS - T0)) s" >> "$L/val_eval.log"
snapshots_stop
ls -la "$OUT"
