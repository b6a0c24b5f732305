#!/usr/bin/env bash
# Build the Python site the device scripts carry (SITE_TAR, experiments/device/env.sh): the packages the device
# machine lacks (MuJoCo, MJX, mink, trimesh, OMPL and what they import), as cp312 manylinux wheels from the
# registry, unpacked into one folder without what the runs never import (MuJoCo's docs, headers, test data and
# viewer, the tests, PyOpenGL and glfw, which only rendering needs), xz-compressed: ~9.5 MiB. The machine already
# has JAX, flax, optax, orbax, numba, NumPy and SciPy; none of those is carried, so its own stay in use.
#
#   bash experiments/device/site.sh                      # writes .carry/site312.tar.xz
#   CHECK_PY=python3.12 bash experiments/device/site.sh  # and imports the package with it (needs jax, flax there)
#
# The versions are pyproject.toml's pins and, for their dependencies, the ones checked on 2026-12-24.
set -eu
OUT_TAR=${OUT_TAR:-.carry/site312.tar.xz}; WHL=${WHL:-.carry/whl312}; SITE=${SITE_DIR:-.carry/site312}
PKGS="mujoco==4.0.1 mujoco-core==4.0.1 mujoco-mjx==3.17.0 mink==1.3.0 qpsolvers==4.13.0 daqp==0.11.0
      trimesh==5.2.5 ompl==2.0.1 tqdm==4.70.1 absl-py==2.5.1 etils==1.15.0 importlib_resources==7.1.0 zipp==4.1.2"
mkdir -p "$WHL" "$(dirname "$OUT_TAR")"
for p in $PKGS; do
    python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
        --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
        --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d "$WHL" "$p" 2>&1 | grep -v "^WARNING: Location" || true
done
rm -rf "$SITE" && mkdir -p "$SITE"
for w in "$WHL"/*.whl; do python3 -m zipfile -e "$w" "$SITE"; done
rm -rf "$SITE"/mujoco/{doc,include,testdata,usd} "$SITE"/mujoco/mjx/{test_data,integration_test} "$SITE"/OpenGL "$SITE"/glfw
find "$SITE" -name "*_test.py" -delete
find "$SITE" -name "__pycache__" -prune -exec rm -rf {} +
if [ -n "${CHECK_PY:-}" ]; then
    PYTHONPATH=$SITE:$PWD JAX_PLATFORMS=cpu "$CHECK_PY" -c \
        "import gadget_jax.robot, gadget_jax.check.device, experiments.eval, ompl, mink; from mujoco import mjx"
    echo "import check passed with $CHECK_PY"
fi
tar cJf "$OUT_TAR.tmp" -C "$SITE" . && mv -f "$OUT_TAR.tmp" "$OUT_TAR"
ls -la "$OUT_TAR"
