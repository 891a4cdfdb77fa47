# d3d: `make demo` (the main job) and `make test` (the full suite), both on top of `make build`.
# Native pieces are fetched into .deps/ by scripts/deps.sh (idempotent; package registries only).
CARGO ?= cargo
export D3D_ASSETS ?= $(CURDIR)/.deps/assets

.PHONY: all build build-cuda deps test-deps test test-slurm python demo bench fmt clippy clean-deps

all: build

deps:
	@bash scripts/deps.sh build

test-deps:
	@bash scripts/deps.sh test

build: deps
	$(CARGO) build --release --bin d3d

# The GPU build: the same sources against the full torch==2.13.0 (CUDA run-time from its
# wheels), linked with --no-as-needed so libtorch_cuda stays (tch-rs #980). An explicit
# --target keeps these flags off the build scripts. Binary:
# target/cuda/x86_64-unknown-linux-gnu/release/d3d, then `--device cuda` (or auto).
CUDA_TARGET = x86_64-unknown-linux-gnu
CUDA_RPATH = -C link-arg=-Wl,-rpath,$$ORIGIN/../../../../.deps/mujoco/lib \
	-C link-arg=-Wl,-rpath,$$ORIGIN/../../../../.deps/libtorch-cuda/lib
build-cuda: deps
	bash scripts/deps.sh cuda
	LIBTORCH=$(CURDIR)/.deps/libtorch-cuda \
	RUSTFLAGS='-C link-arg=-Wl,--no-as-needed -C link-arg=-ltorch_cuda $(CUDA_RPATH)' \
	$(CARGO) build --release --bin d3d --target $(CUDA_TARGET) --target-dir target/cuda

# the Rust suite, then the Python package's (its wheel installed into .deps/pyref, pytest)
test: build test-deps
	D3D_PYREF=$(CURDIR)/.deps/pyref/bin/python PYO3_PYTHON=$(CURDIR)/.deps/pyref/bin/python \
		$(CARGO) test --release --workspace
	bash scripts/python.sh test

# The Python package: target/wheels/d3d-*.whl for $(PYTHON) (default python3), by maturin.
python: deps
	bash scripts/python.sh wheel

# The Slurm runner against a real one-node Slurm on this host (installs Debian's slurm-wlm
# and munge where missing, as root; a few minutes): scripts/slurm_test.sh.
test-slurm: build
	bash scripts/slurm_test.sh

demo: build
	bash scripts/demo.sh

bench: build
	./target/release/d3d bench env

fmt:
	$(CARGO) fmt --all

clippy:
	$(CARGO) clippy --release --all-targets -- -D warnings

clean-deps:
	rm -rf .deps
