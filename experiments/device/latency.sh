#!/usr/bin/env bash
# One device call: the latency of `plan`'s device call and the rate of the batched one under the CBF's two branch
# modes (`sampling.cbf.BRANCHES`: cond, select) and with XLA's command buffers extended to conditionals and loops
# (CB), each variant in its own process (XLA_FLAGS are read when the backend starts): experiments.bench.device_latency
# on the validation sets; and `select` with the compact slot layouts (scene.arrays.COMPACT_CAPACITIES). JSON in
# results/bench/device_latency/<variant>_<device>.json; $OUT/snap.tgz is rewritten every 30 s and at the end.
# Validation problems only: the choice of the modes is made here.
#
#   SITE_TAR=.carry/site312.tar.xz bash experiments/device/latency.sh
#   VARIANTS="select cond" SITE_TAR=.carry/site312.tar.xz bash experiments/device/latency.sh
#   VARIANTS="products_highest products_default products_elementwise" SITE_TAR=... bash experiments/device/latency.sh
#   VARIANTS="products_highest chunks_wide switches_traced" SITE_TAR=... bash experiments/device/latency.sh
#   VARIANTS="products_highest products_elementwise" FORM_EXTRA="--batch-samples 30" N=1 SITE_TAR=... bash ...
# PREFIX=<name>_ prefixes the JSON and log names (e.g. so that a later call's baseline does not overwrite an earlier one)
set -u; T0=$SECONDS; BUDGET=${BUDGET:-540}; OUT=${OUT:-/tmp/out}
# shellcheck source=experiments/device/env.sh
source "$(dirname "$0")/env.sh"
bench_call latency results/bench/device_latency || exit 3
CB="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE"
# select_compact: select with each Scene in the smallest slot layout that holds it (scene.arrays.COMPACT_CAPACITIES)
for v in ${VARIANTS:-select select_compact cond cond_cb select_cb}; do
    [ "$(seconds_left)" -gt 40 ] || break
    case $v in *_cb) flags="$CB" ;; *) flags="" ;; esac
    extra=""; lim=${LIMIT:-85}
    [ "$v" = select ] && { extra="--pieces --batch-samples ${BATCH_SAMPLES:-30 8} --chunk 16"; lim=${LIMIT_FIRST:-270}; }
    [ "$v" = select_compact ] && { extra="--pieces --compact-slots --batch-samples 30"; lim=${LIMIT_COMPACT:-200}; }
    b=${v%_cb}; b=${b%_compact}
    # products_<form>, chunks_<form>, switches_<form>: the kinematics' products, the stages' loop chunks or the CBF's
    # switches in another form (env.sh's form_flag), with the call's parts; the other forms the library's
    form=$(form_flag "$v")
    # (FORM_EXTRA: their arguments instead of --pieces, e.g. "--batch-samples 30" for the batched call's rate)
    [ -n "$form" ] && { b=auto; extra=${FORM_EXTRA:---pieces}; lim=${LIMIT_PRODUCTS:-150}; }
    # shellcheck disable=SC2086  # extra and form are lists
    XLA_FLAGS="$flags" timeout "$(capped "$lim")" python3 -m experiments.bench.device_latency \
        --branches "$b" $form --num-problems "${N:-2}" $extra --out "$R/${PREFIX:-}${v}_${dev}.json" > "$L/${PREFIX:-}$v.log" 2>&1
    echo "$v rc $? at $((SECONDS - T0)) s" | tee -a "$L/jobs.log"
    snapshot
done
snapshots_stop
ls -la "$OUT"
