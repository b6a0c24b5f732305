#!/usr/bin/env bash
# One device call: where `plan`'s device call spends its time (experiments.bench.device_profile: a profiler trace of
# `device_plan` on one validation problem a family, summarised by kernel), for each variant in VARIANTS, each in its
# own process: products_<form> (the kinematics' products, experiments.bench.device_latency.use_products),
# chunks_<form> (the stages' loop chunks, `use_chunks`) or switches_<form> (`use_switches`; env.sh's form_flag); then the batched call
# over BATCH validation queries (default 64; 0: none). JSON in results/bench/device_profile/<variant>_<device>.json;
# $OUT/snap.tgz is rewritten every 30 s and at the end.
#
#   SITE_TAR=.carry/site312.tar.xz BUDGET=450 bash experiments/device/profile.sh
#   VARIANTS="products_highest chunks_wide" BATCH=0 SITE_TAR=.carry/site312.tar.xz bash experiments/device/profile.sh
#   VARIANTS=chunks_wide BATCH=0 EXTRA="--keep-trace --repeats 1" SITE_TAR=... bash experiments/device/profile.sh
#   VARIANTS=products_highest BATCH=0 EXTRA="--plan" PREFIX=plan_ SITE_TAR=... bash ...   # gj.plan end to end
#   VARIANTS=none PREFIX=nocb_ BATCH_XLA_FLAGS=--xla_gpu_enable_command_buffer= SITE_TAR=... bash ...  # batch: sources
set -u; T0=$SECONDS; BUDGET=${BUDGET:-450}; OUT=${OUT:-/tmp/out}
# shellcheck source=experiments/device/env.sh
source "$(dirname "$0")/env.sh"
bench_call profile results/bench/device_profile || exit 3
for v in ${VARIANTS:-products_highest products_elementwise chunks_wide}; do
    [ "$(seconds_left)" -gt 40 ] || break
    [ "$v" = none ] && continue
    arg=$(form_flag "$v")
    [ -n "$arg" ] || { echo "unknown variant $v" | tee -a "$L/jobs.log"; continue; }
    # shellcheck disable=SC2086  # arg is two words, EXTRA a list (e.g. "--keep-trace --repeats 1")
    # VARIANT_XLA_FLAGS: as BATCH_XLA_FLAGS, for the single calls (command buffers hide 13 of the 15.6 ms, H200)
    XLA_FLAGS="${VARIANT_XLA_FLAGS:-}" timeout "$(capped "${LIMIT:-150}")" python3 -m experiments.bench.device_profile $arg ${EXTRA:-} \
        --out "$R/${PREFIX:-}${v}_${dev}.json" > "$L/${PREFIX:-}$v.log" 2>&1
    echo "$v rc $? at $((SECONDS - T0)) s" | tee -a "$L/jobs.log"
    snapshot
done
if [ "${BATCH:-64}" -gt 0 ] && [ "$(seconds_left)" -gt 40 ]; then  # the batched call, the library's forms
    # BATCH_XLA_FLAGS: e.g. --xla_gpu_enable_command_buffer= (every kernel named by its op, for the sources' map)
    # shellcheck disable=SC2086  # BATCH_EXTRA is a list
    XLA_FLAGS="${BATCH_XLA_FLAGS:-}" timeout "$(capped "${LIMIT:-150}")" python3 -m experiments.bench.device_profile \
        --batch-queries "${BATCH:-64}" ${BATCH_EXTRA:-} --out "$R/${PREFIX:-}batch${BATCH:-64}_${dev}.json" > "$L/${PREFIX:-}batch.log" 2>&1
    echo "batch ${BATCH:-64} rc $? at $((SECONDS - T0)) s" | tee -a "$L/jobs.log"
fi
snapshots_stop
ls -la "$OUT"
