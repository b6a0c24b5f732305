#!/usr/bin/env bash
# One device call: `make bench`'s end-to-end `plan` benchmark (experiments/bench/plan.py) on the GPU: N problems
# of each family (default 100), RRTConnect on the machine's cores beside it, the batched device call at BATCHES.
# Records resume (results/bench/plan_<device>.jsonl); $OUT/snap.tgz (records, summary, logs) is rewritten
# every 30 s and at the end.
#
#   SITE_TAR=.carry/site312.tar.xz bash experiments/device/bench_plan.sh
#   N=20 BATCHES="1 16" SITE_TAR=.carry/site312.tar.xz bash experiments/device/bench_plan.sh
set -u; BUDGET=${BUDGET:-560}; OUT=${OUT:-/tmp/out}
# shellcheck source=experiments/device/env.sh
source "$(dirname "$0")/env.sh"
L=${LOGDIR_RUN:-results/device/bench_plan_$(date +%F)}
device_begin "$L" || exit 3
snapshots results/bench "$L"
# shellcheck disable=SC2086  # BATCHES and EXTRA are lists
timeout $((BUDGET - 10)) python3 -m experiments.bench.plan --num-problems "${N:-100}" \
    --batch-sizes ${BATCHES:-1 16 64 256 1024} ${EXTRA:-} >> "$L/bench_plan.log" 2>&1
echo "exit $?" >> "$L/bench_plan.log"
snapshots_stop
tail -5 "$L/bench_plan.log"
