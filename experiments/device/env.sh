# The Python environment of the device scripts (experiments/device/*.sh source this file).
#
# Default: the environment already installed on the machine. `python3` on PATH must import the package and its
# dependencies, OMPL included: e.g. `pip install -e ".[cuda]"` (README, Install) in an activated environment.
#
# Option: WHEELS="<folder> [<folder> ...]" installs every *.whl of those folders offline (no index, no
# dependencies) into SITE (default /tmp/site) first and puts SITE on PYTHONPATH, for a machine without network
# access whose Python has JAX but lacks the rest (build the folders elsewhere with `pip download`), e.g.
#
#   WHEELS=".carry/whl .carry/whl2" bash experiments/device/eval.sh
#
# Option: SITE_TAR=<a .tar.xz of an unpacked site-packages folder> unpacks it into SITE instead (smaller than the
# wheels: xz, and without what the runs never import, e.g. MuJoCo's docs and headers and MJX's test data), e.g.
#
#   SITE_TAR=.carry/site312.tar.xz bash experiments/device/eval.sh

# install_wheels DEST FOLDER...: every *.whl of the folders into DEST (offline, no dependencies)
install_wheels() {
    local dest=$1 whls=() d
    shift
    for d in "$@"; do
        compgen -G "$d/*.whl" > /dev/null || { echo "WHEELS: no *.whl in $d" >&2; return 1; }
        whls+=("$d"/*.whl)
    done
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$dest" "${whls[@]}"
}

# device_env: set up PYTHONPATH (and the wheels, if WHEELS is set) and fail fast (status 3) when the
# package, MuJoCo or OMPL does not import
device_env() {
    if [ -n "${SITE_TAR:-}" ]; then
        mkdir -p "${SITE:-/tmp/site}" && tar xJf "$SITE_TAR" -C "${SITE:-/tmp/site}" || return 1
        export PYTHONPATH=${SITE:-/tmp/site}:$PWD
    elif [ -n "${WHEELS:-}" ]; then
        # shellcheck disable=SC2086  # WHEELS is a list of folders
        install_wheels "${SITE:-/tmp/site}" $WHEELS || return 1
        export PYTHONPATH=${SITE:-/tmp/site}:$PWD
    else
        export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
    fi
    export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
    python3 -c "import gadget_jax.robot, gadget_jax.check.device, experiments.eval, ompl" || {
        echo "import check failed (see above): install the package (pip install -e \".[cuda]\") or pass" \
             "WHEELS=\"<folders of offline wheels>\" (experiments/device/env.sh)" >&2
        return 3
    }
    # the versions that make numbers differ between machines (a generator's scene in its last bits, see
    # experiments/generalize_data.py), printed into the call's log
    python3 -c "import sys, numpy, jax; print('python', sys.version.split()[0], 'numpy', numpy.__version__, 'jax', jax.__version__)"
}

# device_src: with SRC_TAR=<a .tar.gz of `git archive HEAD experiments gadget_jax robots pyproject.toml`>, unpack
# it into W (default /tmp/w), link data, checkpoints, results and .carry from the checkout, and cd there, so that
# uncommitted edits of the checkout do not travel into the run; without SRC_TAR, nothing (the checkout runs)
device_src() {
    [ -n "${SRC_TAR:-}" ] || return 0
    local here=$PWD w=${W:-/tmp/w} d
    mkdir -p "$w" && tar xzf "$SRC_TAR" -C "$w" || return 1
    for d in checkpoints data results .carry; do ln -sfn "$here/$d" "$w/$d"; done
    cd "$w" || return 1
}

# device_begin LOGDIR: what every device script does first: the log folder and results/bench, the environment
# (`device_env`, status 3 on failure), the GPU's name into LOGDIR/gpu.txt and the cores into LOGDIR/nproc.txt, and a
# compilation cache the calls of one script share
device_begin() {
    mkdir -p "$1" results/bench "${OUT:-/tmp/out}"
    device_env || return 3
    nvidia-smi -L > "$1/gpu.txt" 2>&1; nproc > "$1/nproc.txt"
    export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
}

# bench_call NAME RDIR: how a bench script opens: L (LOGDIR_RUN, or results/device/NAME_<date>), `device_begin`, dev
# (the GPU's kind in lower case, spaces as underscores), R=RDIR made, and `snapshots` of R and L
bench_call() {
    L=${LOGDIR_RUN:-results/device/$1_$(date +%F)}; R=$2
    device_begin "$L" || return 3
    dev=$(python3 -c "import jax; print(jax.devices()[0].device_kind.replace(' ', '_').lower())")
    mkdir -p "$R"
    snapshots "$R" "$L"
}

# snapshots PATH...: write $OUT/$SNAP_NAME (default snap.tgz) from the PATHs now and then every 30 s in the
# background until the script exits, atomically (a temp file renamed), so that a call cut short still brings its
# records back; `snapshot` writes it once more (after each job), `snapshots_stop` ends the loop and writes the last
snapshots() {
    SNAP_PATHS=("$@")
    snapshot
    ( while sleep 30; do snapshot; done ) & SNAP_PID=$!
    trap 'kill $SNAP_PID 2>/dev/null' EXIT
}
snapshot() {
    local f=${SNAP_NAME:-snap.tgz}
    tar czf "${OUT:-/tmp/out}/.$f.tmp" "${SNAP_PATHS[@]}" 2>/dev/null
    mv -f "${OUT:-/tmp/out}/.$f.tmp" "${OUT:-/tmp/out}/$f"
}
snapshots_stop() { kill "$SNAP_PID" 2>/dev/null; snapshot; }

# seconds_left: what is left of the call's BUDGET s since T0 (both set by the script), less 15 s for the last snapshot;
# capped S: S, or seconds_left where that is less
seconds_left() { echo $((BUDGET - 15 - (SECONDS - T0))); }
capped() { local l; l=$(seconds_left); [ "$1" -lt "$l" ] && echo "$1" || echo "$l"; }
# the device benches' flag of a variant named <products|chunks|switches|unroll|frames|local>_<form> (experiments.bench.device_latency's
# use_products / use_chunks / use_switches / use_unroll / use_frames / use_local: one process-wide form otherwise than the library's); nothing for others
form_flag() { case $1 in products_*|chunks_*|switches_*|unroll_*|frames_*|local_*|fieldread_*) echo "--${1%%_*} ${1#*_}" ;; esac; }
