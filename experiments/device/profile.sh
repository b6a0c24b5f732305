#!/usr/bin/env bash
# One device call: where `plan`'s device call spends its time (experiments.bench.device_profile: a profiler trace of
# `device_plan` on one validation problem a family, summarised by kernel), for each form of the kinematics' products
# in PRODUCTS (experiments.bench.device_latency.use_products), each in its own process, then the library's products
# with each form of the stages' loop chunks in CHUNKS (default wide; `use_chunks`), then the batched call over
# BATCH validation queries (default 64; 0: none). JSON in
# results/bench/device_profile/<products>_<device>.json (chunks_<form>_<device>.json); $OUT/snap.tgz is rewritten every 30 s and at the end.
#
#   SITE_TAR=.carry/site312.tar.xz BUDGET=450 bash experiments/device/profile.sh
#   PRODUCTS="highest elementwise default" SITE_TAR=.carry/site312.tar.xz bash experiments/device/profile.sh
set -u; T0=$SECONDS; BUDGET=${BUDGET:-450}; OUT=${OUT:-/tmp/out}
# shellcheck source=experiments/device/env.sh
source "$(dirname "$0")/env.sh"
bench_call profile results/bench/device_profile || exit 3
for pr in ${PRODUCTS:-highest elementwise}; do
    [ "$(seconds_left)" -gt 40 ] || break
    timeout "$(capped "${LIMIT:-150}")" python3 -m experiments.bench.device_profile --products "$pr" \
        --out "$R/${pr}_${dev}.json" > "$L/$pr.log" 2>&1
    echo "$pr rc $? at $((SECONDS - T0)) s" | tee -a "$L/jobs.log"
    snapshot
done
for ch in ${CHUNKS-wide}; do
    [ "$(seconds_left)" -gt 40 ] || break
    timeout "$(capped "${LIMIT:-150}")" python3 -m experiments.bench.device_profile --chunks "$ch" \
        --out "$R/chunks_${ch}_${dev}.json" > "$L/chunks_$ch.log" 2>&1
    echo "chunks $ch rc $? at $((SECONDS - T0)) s" | tee -a "$L/jobs.log"
    snapshot
done
if [ "${BATCH:-64}" -gt 0 ] && [ "$(seconds_left)" -gt 40 ]; then  # the batched call, the library's products
    timeout "$(capped "${LIMIT:-150}")" python3 -m experiments.bench.device_profile --batch-queries "${BATCH:-64}" \
        --out "$R/batch${BATCH:-64}_${dev}.json" > "$L/batch.log" 2>&1
    echo "batch ${BATCH:-64} rc $? at $((SECONDS - T0)) s" | tee -a "$L/jobs.log"
fi
snapshots_stop
ls -la "$OUT"
