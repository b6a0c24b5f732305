#!/usr/bin/env bash
# One device call after bench_plan.sh: the device call's pieces on the validation sets (experiments.bench.device_stages
# --valsets), the voxel field against the dense voxel pass (experiments.bench.voxel_field), then `plan` on VoxelSet
# input (bench_plan.sh with --input voxels, N problems a family, the time left). JSON in results/bench/; $OUT/snap.tgz
# (records, summaries, logs) is rewritten every 30 s and at the end.
#
#   SITE_TAR=.carry/site312.tar.xz bash experiments/device/bench_stages.sh
set -u; T0=$SECONDS; BUDGET=${BUDGET:-570}; OUT=${OUT:-/tmp/out}
# shellcheck source=experiments/device/env.sh
source "$(dirname "$0")/env.sh"
L=${LOGDIR_RUN:-results/device/bench_stages_$(date +%F)}
device_begin "$L" || exit 3
snapshots results/bench "$L"
timeout "${STAGES_LIMIT:-200}" python3 -m experiments.bench.device_stages --valsets --num-problems "${STAGES_N:-1}" \
    > "$L/device_stages.log" 2>&1
echo "device_stages rc $? at $((SECONDS - T0)) s" | tee -a "$L/jobs.log"
timeout "${FIELD_LIMIT:-120}" python3 -m experiments.bench.voxel_field --num-problems 2 \
    --out results/bench/voxel_field_gpu.json > "$L/voxel_field.log" 2>&1
echo "voxel_field rc $? at $((SECONDS - T0)) s" | tee -a "$L/jobs.log"
snapshots_stop
left=$((BUDGET - 10 - (SECONDS - T0)))
[ $left -gt 60 ] && N=${N:-20} BUDGET=$left EXTRA="--input voxels" LOGDIR_RUN=$L bash "$(dirname "$0")/bench_plan.sh"
echo "bench_plan voxels at $((SECONDS - T0)) s" | tee -a "$L/jobs.log"
snapshot
