#!/usr/bin/env bash
# One device call: the GPU measurements of the tables, in the order of JOBS (each capped, records resume):
#   ablate  the CBF grid (experiments.studies.ablate_cbf, n = ABL_N per cell, ABL_QB queries a call: 1 by default, since 16
#           queries of the K = 100 setting asked the H100 for 141 GiB on 2026-12-22) -> results/studies/ablate_cbf_gpu
#   table1  Table 1's diffusion rows (gadget, gadget_nocbf, mpd) on TABLE_ENVS to n = 1000 -> results/eval
#   robots  the cross-robot rows: GADGET and MPD with default.json on ROBOTS' spheres test sets to ROB_N (default 1000),
#           then GADGET with each arm's validated preset (Gen3: self1.json, UR5: self1_smooth.json), each robot
#           capped at ROB_LIMIT s -> results/eval (default.json), results/self_barrier/test_gpu (the arms' presets:
#           a record file holds one configuration, so the second run cannot share the first's folder)
# $OUT/snap.tgz (records, benches, logs) is rewritten every 30 s and at the end.
#
#   SITE_TAR=.carry/site312.tar.xz JOBS="ablate table1" bash experiments/device/tables.sh
set -u; T0=$SECONDS; BUDGET=${BUDGET:-560}; OUT=${OUT:-/tmp/out}
# shellcheck source=experiments/device/env.sh
source "$(dirname "$0")/env.sh"
L=${LOGDIR_RUN:-results/device/tables_$(date +%F)}; ABL_OUT=${ABL_OUT:-results/studies/ablate_cbf_gpu}
device_begin "$L" || exit 3
snapshots results/eval results/self_barrier/test_gpu "$ABL_OUT" "$L"
for job in ${JOBS:-ablate table1}; do
    [ "$(seconds_left)" -gt 30 ] || break
    case $job in
    ablate)
        timeout "$(capped "${ABL_LIMIT:-240}")" python3 -m experiments.studies.ablate_cbf --n "${ABL_N:-100}" --round 25 \
            --query-batch "${ABL_QB:-1}" --timed-first 10 --out "$ABL_OUT" --quiet > "$L/ablate.log" 2>&1
        echo "ablate rc $? at $((SECONDS - T0)) s" | tee -a "$L/jobs.log" ;;
    table1)
        timeout "$(capped "${TABLE_LIMIT:-400}")" python3 -m experiments.eval --robot panda --env "${TABLE_ENVS:-bin,shelf}" \
            --method gadget,gadget_nocbf,mpd --n 1000 --settings experiments/presets/default.json --query-batch 16 \
            --timed-first 100 --out results/eval --no-plot --quiet > "$L/table1.log" 2>&1
        echo "table1 rc $? at $((SECONDS - T0)) s" | tee -a "$L/jobs.log" ;;
    robots)
        for r in ${ROBOTS:-gen3_7dof gen3_6dof ur5}; do
            [ "$(seconds_left)" -gt 30 ] || break
            case $r in ur5) arm=self1_smooth ;; *) arm=self1 ;; esac
            timeout "$(capped "${ROB_LIMIT:-170}")" sh -c "python3 -m experiments.eval --robot $r --env spheres \
                --method gadget,mpd --n ${ROB_N:-1000} --settings experiments/presets/default.json --query-batch 16 \
                --timed-first 100 --out results/eval --no-plot --quiet && python3 -m experiments.eval --robot $r \
                --env spheres --method gadget --n ${ROB_N:-1000} --settings experiments/presets/$arm.json \
                --query-batch 16 --timed-first 100 --out results/self_barrier/test_gpu --no-plot --quiet" \
                >> "$L/robots.log" 2>&1
            echo "robots $r rc $? at $((SECONDS - T0)) s" | tee -a "$L/jobs.log"
        done ;;
    *) echo "unknown job $job" | tee -a "$L/jobs.log" ;;
    esac
    snapshot
done
snapshots_stop
ls -la "$OUT"
