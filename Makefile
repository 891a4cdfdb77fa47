# d3d: `make demo` (the main job) and `make test` (the full suite), both on top of `make build`.
# Native pieces are fetched into .deps/ by scripts/deps.sh (idempotent; package registries only).
CARGO ?= cargo
export D3D_ASSETS ?= $(CURDIR)/.deps/assets

.PHONY: all build deps test-deps test demo bench fmt clippy clean-deps

all: build

deps:
	@bash scripts/deps.sh build

test-deps:
	@bash scripts/deps.sh test

build: deps
	$(CARGO) build --release --bin d3d

test: build test-deps
	D3D_PYREF=$(CURDIR)/.deps/pyref/bin/python $(CARGO) test --release --workspace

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
