#!/usr/bin/env bash
# One device call: GADGET, GADGET with recovery (GPU) and Bi-RRT (CPU workers) on every task family (device_eval.sh, rounds
# ROUNDS, records in results/everyday/test, resumable; TS_FAMS rebuilds test sets first). $OUT/snap.tgz comes back.
#
#   WHEELS=".carry/whl .carry/whl2" WORKERS=8 bash experiments/device/everyday.sh
set -u; T0=$SECONDS; BUDGET=${BUDGET:-555}
# shellcheck source=experiments/device/env.sh
source "$(dirname "$0")/env.sh"; device_src || exit 2  # SRC_TAR: a committed snapshot instead of the checkout
L=${LOGDIR_RUN:-results/device/everyday_$(date +%F)}; mkdir -p "$L" "$OUT"
nvidia-smi -L > "$L/gpu.txt" 2>&1; nproc > "$L/nproc.txt"
device_env || exit 3  # WHEELS="<folders>": offline wheels first (device_env.sh)
FAMS=${FAMS:-tabletop tabletop_under crate cage bookshelf}
TS_FAMS=${TS_FAMS:-}  # sets to (re)build first, e.g. "tabletop_under" (make_testsets is deterministic); all are committed
if [ -n "$TS_FAMS" ]; then
    SETS=$(for f in $TS_FAMS; do printf "panda_%s," "$f"; done); SETS=${SETS%,}
    timeout "${TS_LIMIT:-200}" python3 -m experiments.data.make_testsets --out data/testsets --n "${NT:-1000}" --sets "$SETS" \
        --workers "${TS_WORKERS:-15}" > "$L/make_testsets.log" 2>&1; echo "make_testsets rc $? at $((SECONDS - T0)) s" | tee -a "$L/make_testsets.log"
    (cd data/testsets && tar czf "$OUT/testsets.tgz" $(for f in $TS_FAMS; do ls -d "panda_$f.json" "panda_$f.json.gz" ".work/panda_$f" 2>/dev/null; done) testsets.json)
fi
ENVL=$(for f in $FAMS; do { [ -f "data/testsets/panda_$f.json" ] || [ -f "data/testsets/panda_$f.json.gz" ]; } && printf "%s," "$f"; done); ENVL=${ENVL%,}
[ -n "$ENVL" ] || { echo "no everyday test set finished"; exit 4; }
left=$((BUDGET - (SECONDS - T0)))
unset WHEELS SITE_TAR
PANDA_ENVS=$ENVL PANDA_DIFF=gadget,gadget_recover PANDA_OMPL=birrt EVAL_OUT=results/everyday/test OMPL=1 WORKERS=${WORKERS:-8} \
    BENCH=0 ROUNDS="${ROUNDS:-100 200}" QUERY_BATCH=4 DEADLINE_S=$left EVAL_UNTIL=$((left - 25)) LOGDIR=$L \
    SNAP="results/everyday/test $L" OUT=$OUT bash experiments/device/eval.sh
ls -la "$OUT"
