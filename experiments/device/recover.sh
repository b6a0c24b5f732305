#!/usr/bin/env bash
# One device call: GADGET with recovery (`gadget_recover`; each record also holds pure GADGET's outcome, the
# diffusion stage being the same samples and check) for each model of MODELS on the Panda test sets of FAMS, in
# rounds of ROUNDS (every model and family gets problems 0..n-1 before any gets more), into
# EVAL_OUT/<model>/panda_<family>/ (default results/everyday/test_gpu; records resume). The recovery stages run on
# the machine's CPU (its HostChecker: numba if installed, else the numpy checker, which gadget_jax.check.host
# warns of at import, in the eval logs; the records do not name it).
# $OUT/snap.tgz (records and logs) is rewritten every 30 s and at the end.
#
#   SITE_TAR=.carry/site312.tar.xz bash experiments/device/recover.sh
#   MODELS=gadget_panda FAMS=spheres,bin,shelf ROUNDS="100 300" bash experiments/device/recover.sh
set -u; T0=$SECONDS; BUDGET=${BUDGET:-560}
# shellcheck source=experiments/device/env.sh
source "$(dirname "$0")/env.sh"
EVAL_OUT=${EVAL_OUT:-results/everyday/test_gpu}; L=${LOGDIR_RUN:-results/device/recover_$(date +%F)}; OUT=${OUT:-/tmp/out}
mkdir -p "$EVAL_OUT"
device_begin "$L" || exit 3
MODELS=${MODELS:-gadget_mixed gadget_panda}
FAMS=${FAMS:-tabletop,tabletop_under,crate,cage,bookshelf}
snapshots "$EVAL_OUT" "$L"
for n in ${ROUNDS:-100 200}; do
    for m in $MODELS; do
        left=$(seconds_left); [ "$left" -gt 20 ] || break 2
        timeout "$left" python3 -m experiments.eval --robot panda --env "$FAMS" --method gadget_recover \
            --checkpoint "checkpoints/$m" --settings experiments/presets/default.json --n "$n" \
            --timed-first "${TIMED_FIRST:-1000}" --out "$EVAL_OUT/$m" --no-plot --quiet >> "$L/eval_$m.log" 2>&1
        echo "$m n=$n rc $? at $((SECONDS - T0)) s" | tee -a "$L/rounds.log"
    done
done
snapshots_stop
ls -la "$OUT"
