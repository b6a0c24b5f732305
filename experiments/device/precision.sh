#!/usr/bin/env bash
# experiments.bench.precision on the device (FK against MuJoCo, the near-contact goals against the host checker), with
# this tree's code and, where OLD_TAR is given, with an older commit's code beside it (its kinematics as they were;
# the bench module and the MuJoCo reference it reads, `check/reference.py`, are this tree's, copied in).
# Writes $OUT/precision.json and $OUT/precision_old.json.
#
# Here, once: git archive bb7d935 experiments gadget_jax robots pyproject.toml | gzip > .carry/src_old.tgz
# The call (carry .carry/site312.tar.xz .carry/src_old.tgz):
#   SITE_TAR=.carry/site312.tar.xz OLD_TAR=.carry/src_old.tgz bash experiments/device/precision.sh
set -u; OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
# shellcheck source=experiments/device/env.sh
source "$(dirname "$0")/env.sh"; device_src || exit 2
device_env || exit 3
nvidia-smi -L > "$OUT/gpu.txt" 2>&1
python3 -m experiments.bench.precision --out "$OUT/precision.json" > "$OUT/precision.log" 2>&1
echo "precision rc $?" | tee -a "$OUT/precision.log"
if [ -n "${OLD_TAR:-}" ]; then
    old=${OLD_DIR:-/tmp/old_src}; here=$PWD
    rm -rf "$old" && mkdir -p "$old" && tar xzf "$OLD_TAR" -C "$old" && ln -s "$here/data" "$old/data" \
        && cp "$here/experiments/bench/precision.py" "$old/experiments/bench/precision.py" \
        && cp "$here/gadget_jax/check/reference.py" "$old/gadget_jax/check/reference.py" \
        && (cd "$old" && PYTHONPATH="${SITE:-/tmp/site}:$old" python3 -m experiments.bench.precision \
            --out "$OUT/precision_old.json" > "$OUT/precision_old.log" 2>&1)
    echo "precision (old code) rc $?" | tee -a "$OUT/precision_old.log"
fi
ls -la "$OUT"
