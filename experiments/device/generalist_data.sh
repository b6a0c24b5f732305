#!/usr/bin/env bash
# Generalist model, stage 1 (one device call): the mixed training set (make_data --families, resumable shards in
# /tmp/mixed on the machine) on DW CPU workers and, on an H100 only, Table 1's diffusion rows towards n = 1000 on the
# GPU at the same time. Stage 2 (device_generalist_train.sh) must follow on the same warm machine (it reads /tmp/mixed).
#
#   WHEELS=".carry/whl .carry/whl2" BUDGET=510 bash experiments/device/generalist_data.sh
set -u; T0=$SECONDS; BUDGET=${BUDGET:-550}
# shellcheck source=experiments/device/env.sh
source "$(dirname "$0")/env.sh"; device_src || exit 2  # SRC_TAR: a committed snapshot instead of the checkout
L=${LOGDIR_RUN:-results/device/mixed_$(date +%F)}; mkdir -p "$L" "$OUT"
nvidia-smi -L > "$L/gpu.txt" 2>&1; nproc > "$L/nproc.txt"
device_env || exit 3  # WHEELS="<folders>": offline wheels first (device_env.sh)
FAM=${FAM:-spheres:0.4,bin:0.1,shelf:0.1,tabletop:0.1,tabletop_under:0.075,crate:0.075,cage:0.075,bookshelf:0.075}
( JAX_PLATFORMS=cpu timeout $((BUDGET - 45)) python3 -m experiments.data.make_data --out /tmp/mixed --num-scenes 20000 --shard-size 50 \
      --families "$FAM" --workers "${DW:-13}" > "$L/make_data.log" 2>&1
  echo "make_data rc $? at $((SECONDS - T0)) s" >> "$L/make_data.log"
  JAX_PLATFORMS=cpu python3 -m experiments.data.make_data --out /tmp/mixed --strip-to /tmp/strip >> "$L/make_data.log" 2>&1
  cp /tmp/mixed/dataset.json /tmp/strip/ 2>/dev/null
  tar czf "$OUT/mixed_strip.tgz" -C /tmp strip; echo "stripped $(ls /tmp/strip | wc -l) files at $((SECONDS - T0)) s" >> "$L/make_data.log" ) &
dg=$!
if grep -q "H100" "$L/gpu.txt"; then
    left=$((BUDGET - 60 - (SECONDS - T0)))
    unset WHEELS SITE_TAR
    OMPL=0 BENCH=0 ROUNDS=1000 QUERY_BATCH=4 DEADLINE_S=$left EVAL_UNTIL=$((left - 20)) LOGDIR=$L/table1 \
        SNAP="results/eval $L" OUT=$OUT bash experiments/device/eval.sh
fi
wait $dg
(tar czf "$OUT/.s.tmp" results/eval "$L" 2>/dev/null; mv -f "$OUT/.s.tmp" "$OUT/snap.tgz")
ls -la "$OUT"
