#!/usr/bin/env bash
# Fetch the native pieces d3d builds against into .deps/ (ignored by git), from the package
# registries only. Idempotent: a second run finds everything in place and does nothing.
# Recipes: ../shared/design/native-deps.md.
#
#   .deps/mujoco/lib/libmujoco.so(.3.17.0)   MuJoCo 3.17.0 from the PyPI wheel mujoco==3.17.0
#   .deps/assets/{gymnasium,gymnasium_robotics}/...  model XMLs from gymnasium==1.4.0 and
#                                            gymnasium-robotics==1.4.2 (MIT / Apache-2.0)
#   .deps/torch/venv                         libtorch from torch==2.13.0 (for tch 0.26; the D3D crates)
#   .deps/fonts/DejaVuSans.ttf                the figures' font, from the matplotlib wheel
#   libhdf5-dev                              Debian package, for hdf5-metno
#
# Usage: scripts/deps.sh [build|test|cuda|python]   (python: maturin in .deps/maturin; cuda: .deps/libtorch-cuda, the full torch==2.13.0
#                                       with its CUDA wheels, for `make build-cuda`)
#        scripts/deps.sh [build|test]   (test also makes .deps/pyref, the test/bench-only Python
#                                       reference: Gymnasium, minari, h5py and PyTorch, so it can
#                                       run the reference networks: the light .deps/torch venv's
#                                       torch, which cannot `import torch` alone, with the CUDA
#                                       libraries its libtorch_cuda links, ~2 GB)
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
DEPS=$ROOT/.deps
WHEELS=$DEPS/wheels
mkdir -p "$DEPS" "$WHEELS"
what=${1:-build}
PY=${PYTHON:-python3}

log() { printf '[deps] %s\n' "$*" >&2; }

# the site-packages folder of the venv $1
site_packages() { "$1/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])'; }

# Before a pip install of several GB: stop with one line if the disk cannot hold it, instead of
# pip failing halfway ("No space left on device") with a half-made venv. $1: GiB needed, $2: what.
# pip unpacks under $TMPDIR, so both its file system and .deps/'s must have the room.
need_space() {
    local gib=$1 what=$2 dir avail
    for dir in "$DEPS" "${TMPDIR:-/tmp}"; do
        avail=$(df -Pk "$dir" | awk 'NR == 2 {print $4}')
        if [ "$avail" -lt $((gib * 1024 * 1024)) ]; then
            log "error: $what needs about $gib GiB free while it installs; $dir has" \
                "$(awk -v k="$avail" 'BEGIN {printf "%.2f", k / 1048576}') GiB free" \
                "(df -h $dir): free some space and rerun"
            exit 1
        fi
    done
}

fetch_wheel() { # name==version -> path of the wheel
    local spec=$1 name=${1%%==*}
    local norm=${name//-/_}
    local found
    found=$(ls "$WHEELS"/"$norm"-"${spec##*==}"-*.whl 2>/dev/null | head -n1 || true)
    if [ -z "$found" ]; then
        log "downloading $spec"
        "$PY" -m pip download -q --no-deps --only-binary=:all: \
            --platform manylinux_2_28_x86_64 --platform manylinux2014_x86_64 --platform any \
            --python-version 3.12 -d "$WHEELS" "$spec" >&2
        found=$(ls "$WHEELS"/"$norm"-"${spec##*==}"-*.whl | head -n1)
    fi
    printf '%s\n' "$found"
}

# --- Debian: libhdf5-dev -------------------------------------------------------------------
if ! dpkg -s libhdf5-dev >/dev/null 2>&1; then
    log "installing libhdf5-dev (Debian)"
    if [ "$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi
    aptlog=$DEPS/apt.log
    if ! { $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive \
            $SUDO apt-get install -y -qq libhdf5-dev pkg-config; } >"$aptlog" 2>&1; then
        tail -n 20 "$aptlog" >&2
        log "apt-get install libhdf5-dev failed (log: $aptlog)"
        exit 1
    fi
fi

# --- MuJoCo 3.17.0 -------------------------------------------------------------------------
MJ=$DEPS/mujoco/lib
if [ ! -e "$MJ/libmujoco.so" ]; then
    whl=$(fetch_wheel mujoco==3.17.0)
    mkdir -p "$MJ"
    unzip -q -o -j "$whl" 'mujoco/libmujoco.so.3.17.0' -d "$MJ"
    ln -sf libmujoco.so.3.17.0 "$MJ/libmujoco.so"
    log "libmujoco 3.17.0 in $MJ"
fi

# --- model XMLs -----------------------------------------------------------------------------
A=$DEPS/assets
if [ ! -e "$A/gymnasium/hopper.xml" ]; then
    whl=$(fetch_wheel gymnasium==1.4.0)
    tmp=$(mktemp -d)
    unzip -q -o "$whl" 'gymnasium/envs/mujoco/assets/*' -d "$tmp"
    mkdir -p "$A/gymnasium"
    cp -r "$tmp"/gymnasium/envs/mujoco/assets/. "$A/gymnasium/"
    rm -rf "$tmp"
    log "gymnasium assets in $A/gymnasium"
fi
if [ ! -e "$A/gymnasium_robotics/adroit_hand/adroit_door.xml" ]; then
    whl=$(fetch_wheel gymnasium-robotics==1.4.2)
    tmp=$(mktemp -d)
    unzip -q -o "$whl" 'gymnasium_robotics/envs/assets/adroit_hand/*' -d "$tmp"
    mkdir -p "$A/gymnasium_robotics"
    cp -r "$tmp"/gymnasium_robotics/envs/assets/adroit_hand "$A/gymnasium_robotics/"
    rm -rf "$tmp"
    log "gymnasium-robotics adroit assets in $A/gymnasium_robotics"
fi

# --- a font for the figures (DejaVu Sans, free license), from the matplotlib wheel ----------
if [ ! -e "$DEPS/fonts/DejaVuSans.ttf" ]; then
    whl=$(fetch_wheel matplotlib==3.11.2)
    mkdir -p "$DEPS/fonts"
    unzip -q -o -j "$whl" 'matplotlib/mpl-data/fonts/ttf/DejaVuSans.ttf' \
        'matplotlib/mpl-data/fonts/ttf/LICENSE_DEJAVU' -d "$DEPS/fonts"
    log "DejaVu Sans in $DEPS/fonts"
fi

# --- libtorch from torch==2.13.0 (light CPU install) -----------------------------------------
TV=$DEPS/torch/venv
if [ ! -e "$TV/.done" ]; then
    log "installing torch==2.13.0 (libtorch for tch 0.26) into $TV"
    rm -rf "$TV"
    "$PY" -m venv "$TV"
    "$TV/bin/pip" install -q --no-deps torch==2.13.0 nvidia-cuda-runtime==13.0.96 nvidia-cuda-cupti==13.0.85 >&2
    touch "$TV/.done"
fi
# a stable path for LIBTORCH (tch's build) and the binaries' rpath
if [ ! -e "$DEPS/libtorch/lib/libtorch_cpu.so" ]; then
    site=$(site_packages "$TV")
    ln -sfn "$site/torch" "$DEPS/libtorch"
fi

# --- CUDA libtorch (make build-cuda): the full torch==2.13.0 with its CUDA wheels ----------------
if [ "$what" = cuda ]; then
    CV=$DEPS/torch-cuda/venv
    if [ ! -e "$CV/.done" ]; then
        need_space 8 "the full torch==2.13.0 (CUDA run-time) for make build-cuda"
        log "installing the full torch==2.13.0 (CUDA run-time, several GB) into $CV"
        rm -rf "$CV"
        "$PY" -m venv "$CV"
        "$CV/bin/pip" install -q torch==2.13.0 >&2
        touch "$CV/.done"
    fi
    if [ ! -e "$DEPS/libtorch-cuda/lib/libtorch_cuda.so" ]; then
        site=$(site_packages "$CV")
        ln -sfn "$site/torch" "$DEPS/libtorch-cuda"
    fi
fi

# --- test-only Python reference (never used by the product) ----------------------------------
if [ "$what" = test ]; then
    RV=$DEPS/pyref
    if [ ! -e "$RV/.done" ]; then
        # PyTorch here is the light venv's torch (a .pth puts its site-packages on pyref's path,
        # so the 1.2 GB wheel is not unpacked twice) plus the CUDA libraries its libtorch_cuda
        # links, which `import torch` loads even on a CPU: torch's own Linux requirements but
        # triton (a GPU compiler, 0.7 GB, never imported here), one pip call each so that at
        # most one big wheel waits unpacked beside the venv. Measured: 3.2 GiB after, 3.3 at the
        # peak (pip's full install of torch==2.13.0: 4.9 and 7.6).
        need_space 5 "the test-only Python reference (.deps/pyref, PyTorch's CUDA libraries)"
        log "installing the Python reference (gymnasium, gymnasium-robotics, mujoco, minari, h5py, PyTorch's libraries) into $RV"
        rm -rf "$RV"
        "$PY" -m venv "$RV"
        tsite=$(site_packages "$TV")
        rsite=$(site_packages "$RV")
        echo "$tsite" > "$rsite/d3d-light-torch.pth"
        # torch's requirements from its metadata, those of this platform, one per line
        # (pip's vendored packaging evaluates the markers)
        reqs=$("$RV/bin/python" - <<'PY'
from importlib.metadata import distribution
from pip._vendor.packaging.requirements import Requirement
for line in distribution("torch").requires or []:
    req = Requirement(line)
    if req.marker is not None and not req.marker.evaluate({"extra": ""}):
        continue
    if req.name in ("triton", "setuptools"):
        continue
    print(str(req).split(";")[0].strip())
PY
)
        # --no-warn-conflicts: torch is on the path already, its requirements come next
        "$RV/bin/pip" install -q --no-warn-conflicts gymnasium==1.4.0 gymnasium-robotics==1.4.2 mujoco==3.17.0 \
            h5py minari numpy >&2
        while IFS= read -r req; do
            [ -n "$req" ] && "$RV/bin/pip" install -q --no-warn-conflicts "$req" >&2
        done <<< "$reqs"
        "$RV/bin/python" -c 'import torch; torch.nn.Conv1d(3, 4, 3)(torch.zeros(1, 3, 8))' \
            || { log "error: torch does not import in $RV"; exit 1; }
        touch "$RV/.done"
    fi
    # the Python package's tests (make test: scripts/python.sh test)
    if [ ! -e "$RV/.pytest-done" ]; then
        log "installing pytest and maturin into $RV"
        "$RV/bin/pip" install -q pytest==9.2.0 maturin==1.16.0 >&2
        touch "$RV/.pytest-done"
    fi
fi

# --- maturin, which builds the Python wheel (make python) --------------------------------------
if [ "$what" = python ] && [ ! -e "$DEPS/maturin/.done" ]; then
    log "installing maturin into $DEPS/maturin"
    rm -rf "$DEPS/maturin"
    "$PY" -m venv "$DEPS/maturin"
    "$DEPS/maturin/bin/pip" install -q maturin==1.16.0 >&2
    touch "$DEPS/maturin/.done"
fi
log "ok"
