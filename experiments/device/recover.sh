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
mkdir -p "$L" "$EVAL_OUT" "$OUT"
device_env || exit 3
nvidia-smi -L > "$L/gpu.txt" 2>&1; nproc > "$L/nproc.txt"
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
MODELS=${MODELS:-gadget_mixed gadget_panda}
FAMS=${FAMS:-tabletop,tabletop_under,crate,cage,bookshelf}
snap() { tar czf "$OUT/.s.tmp" "$EVAL_OUT" "$L" 2>/dev/null; mv -f "$OUT/.s.tmp" "$OUT/snap.tgz"; }
( while sleep 30; do snap; done ) & sp=$!
trap 'kill $sp 2>/dev/null' EXIT
for n in ${ROUNDS:-100 200}; do
    for m in $MODELS; do
        left=$((BUDGET - 15 - (SECONDS - T0))); [ $left -gt 20 ] || break 2
        timeout $left python3 -m experiments.eval --robot panda --env "$FAMS" --method gadget_recover \
            --checkpoint "checkpoints/$m" --settings experiments/presets/default.json --n "$n" \
            --timed-first "${TIMED_FIRST:-1000}" --out "$EVAL_OUT/$m" --no-plot --quiet >> "$L/eval_$m.log" 2>&1
        echo "$m n=$n rc $? at $((SECONDS - T0)) s" | tee -a "$L/rounds.log"
    done
done
kill $sp 2>/dev/null; snap
ls -la "$OUT"
