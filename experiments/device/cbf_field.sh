#!/usr/bin/env bash
# One device call: the CBF's pair form against its field form (sampling/cbf_field.py) on the validation sets, each
# preset of PRESETS in its own process: `plan` end to end (experiments.bench.plan --split val, N problems a family,
# no RRTConnect, the batched call at BATCHES), then the device call's pieces (experiments.bench.device_stages
# --valsets). JSON in results/bench/*_val_<preset>_<device>.json; $OUT/snap.tgz (records, summaries, logs) is rewritten
# every 30 s and at the end. Validation problems only: the choice between the forms is made here, not on test sets.
#
#   SITE_TAR=.carry/site312.tar.xz bash experiments/device/cbf_field.sh
#   PRESETS="fast10_sub2 fast10_sub2_field_i6" N=12 BATCHES="64" SITE_TAR=.carry/site312.tar.xz bash experiments/device/cbf_field.sh
set -u; T0=$SECONDS; BUDGET=${BUDGET:-570}; OUT=${OUT:-/tmp/out}
# shellcheck source=experiments/device/env.sh
source "$(dirname "$0")/env.sh"
L=${LOGDIR_RUN:-results/device/cbf_field_$(date +%F)}
device_begin "$L" || exit 3
dev=$(python3 -c "import jax; print(jax.devices()[0].device_kind.replace(' ', '_').lower())")
snapshots results/bench "$L"
PRESETS=${PRESETS:-fast10_sub2 fast10_sub2_field_i6 fast10_sub2_field}
for p in $PRESETS; do
    [ "$(seconds_left)" -gt 40 ] || break
    # shellcheck disable=SC2086  # BATCHES is a list
    timeout "$(capped "${PLAN_LIMIT:-130}")" python3 -m experiments.bench.plan --split val --num-problems "${N:-12}" \
        --settings "experiments/presets/$p.json" --no-rrt --batch-sizes ${BATCHES:-64} \
        --out "results/bench/plan_val_${p}_${dev}.json" > "$L/plan_$p.log" 2>&1
    echo "plan $p rc $? at $((SECONDS - T0)) s" | tee -a "$L/jobs.log"
    snapshot
done
for p in $PRESETS; do
    [ "$(seconds_left)" -gt 40 ] || break
    timeout "$(capped "${STAGES_LIMIT:-60}")" python3 -m experiments.bench.device_stages --valsets --num-problems 1 \
        --settings "experiments/presets/$p.json" --out "results/bench/device_stages_val_${p}_${dev}.json" \
        > "$L/stages_$p.log" 2>&1
    echo "stages $p rc $? at $((SECONDS - T0)) s" | tee -a "$L/jobs.log"
    snapshot
done
snapshots_stop
ls -la "$OUT"
