#!/usr/bin/env bash
# The Python package `d3d` (crates/d3d-py): its wheel, and its tests against the installed wheel.
#
#   scripts/python.sh wheel   builds target/wheels/d3d-*.whl with maturin for $PYTHON (python3)
#   scripts/python.sh test    builds the wheel for the test reference (.deps/pyref), installs it
#                             there and runs the package's pytest suite (crates/d3d-py/tests)
#
# The wheel carries the shipped policies (policies/, copied into the package) and links libtorch
# and libmujoco by soname: at import it uses the installed torch==2.13.* and mujoco==3.17.0
# wheels' own copies (crates/d3d-py/python/d3d/_native.py).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
what=${1:-wheel}
PKG=crates/d3d-py/python/d3d

build_wheel() { # $1: maturin, $2: the interpreter the wheel is for
    rm -rf "$PKG/policies" "$PKG"/_d3d*.so
    cp -r policies "$PKG/policies"
    trap 'rm -rf "$ROOT/$PKG/policies"' EXIT
    rm -f target/wheels/d3d-*.whl
    # --auditwheel skip: the wheel must not carry copies of libtorch or libmujoco (see above);
    # it needs the system libhdf5 (Debian libhdf5-103), so its tag is plain `linux`
    PYO3_PYTHON="$2" "$1" build --release --strip --auditwheel skip --compatibility linux \
        -m crates/d3d-py/Cargo.toml \
        -i "$2" --out target/wheels >&2
    ls target/wheels/d3d-*.whl
}

case $what in
wheel)
    bash scripts/deps.sh python
    wheel=$(build_wheel .deps/maturin/bin/maturin "$(command -v "${PYTHON:-python3}")")
    echo "built $wheel"
    echo "install it into a venv that has (or will get) torch==2.13.*:"
    echo "  python -m pip install $wheel"
    ;;
test)
    PY=$ROOT/.deps/pyref/bin/python
    wheel=$(build_wheel .deps/pyref/bin/maturin "$PY")
    "$PY" -m pip install -q --force-reinstall --no-deps "$wheel"
    # from the tests' folder, so the installed package is the one imported
    cd crates/d3d-py/tests
    D3D_REPO=$ROOT D3D_BIN=$ROOT/target/release/d3d "$PY" -m pytest -q -p no:cacheprovider \
        -W ignore::DeprecationWarning .
    ;;
*)
    echo "usage: scripts/python.sh wheel|test" >&2
    exit 2
    ;;
esac
