# scoopnet: the two commands are `make run` and `make test`. Both install what they need
# (rustup target, wasm-bindgen CLI, binaryen's wasm-opt from npm, Debian's Chromium, the
# end2end npm packages) and are safe to repeat.
#
# Build pipeline (no cargo-leptos, see ARCHITECTURE.md):
#   cargo build -p frontend --target wasm32-unknown-unknown --profile wasm-release
#   -> wasm-bindgen --target web -> wasm-opt -Oz -> $(SITE)/pkg/scoopnet{.js,_bg.wasm,.css}
#   cargo build -p scoopnet (the server, which serves $(SITE)).

SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c
.DEFAULT_GOAL := help

# The same build cache as CI's (.ci/run), so `make test` and `make run` warm what CI reuses.
CARGO_TARGET_DIR ?= $(HOME)/.cache/scoopnet/target
export CARGO_TARGET_DIR
TARGET := $(CARGO_TARGET_DIR)

RUST_TOOLCHAIN := 1.95.0
WASM_BINDGEN_VERSION := 0.2.130
BINARYEN_VERSION := 132.0.0
TOOLS_DIR ?= $(HOME)/.cache/scoopnet-tools
WASM_OPT := $(TOOLS_DIR)/binaryen-$(BINARYEN_VERSION)/node_modules/.bin/wasm-opt
# Rust 1.95 emits these wasm features by default; wasm-opt must keep them.
WASM_OPT_FLAGS := -Oz --enable-bulk-memory --enable-mutable-globals --enable-nontrapping-float-to-int \
	--enable-sign-ext --enable-reference-types --enable-multivalue

SITE := $(TARGET)/site
WASM_RAW := $(TARGET)/wasm32-unknown-unknown/wasm-release/frontend.wasm
ADDR ?= 127.0.0.1:3000

export PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD := 1

.PHONY: help run test setup toolchain wasm-bindgen wasm-opt chromium e2e-deps site site-wasm server server-serve check-serve torch-venv bench-torch \
	server-debug fmt-check clippy clippy-wasm cargo-build cargo-test e2e dev wasm-size clean mcap-venv mcap-python

help: ## list the targets
	@grep -E '^[a-z0-9-]+:.*## ' $(MAKEFILE_LIST) | sed -E 's/:.*## /\t/' | column -t -s $$'\t'

# ---------------------------------------------------------------------------------------------
# The two commands

# The server of `make run` is the embedded default alone (`serve` and `users`: no experiment
# side, particle world or Zenoh link; `cargo build --release -p scoopnet` has everything) in the
# `serve` profile (release, burn's crates unoptimised: they only load the checkpoints). The
# server, the browser bundle and the wasm-bindgen CLI build side by side. See README.md for the
# first build's time.
SERVE_BIN := $(TARGET)/serve/scoopnet

run: toolchain wasm-opt ## build (the embedded default) and serve http://$(ADDR)
	@[ -x $(SERVE_BIN) ] || echo "make run: the first build takes about 13 minutes on two cores (later ones seconds): the server, the browser bundle and the wasm-bindgen CLI, side by side."
	@$(MAKE) --no-print-directory -j3 server-serve site
	exec $(SERVE_BIN) serve --addr $(ADDR) --site-root $(SITE)

run-remote: toolchain wasm-bindgen wasm-opt server site ## as run, but the seven cells are agents: seven `scoopnet cell` processes joined over Zenoh (loopback)
	ADDR=$(ADDR) SITE=$(SITE) BIN=$(TARGET)/release/scoopnet server/link/run-remote.sh

test: toolchain wasm-bindgen wasm-opt chromium e2e-deps mcap-venv ## every check: fmt, clippy (host + wasm), cargo tests, MCAP files through Python's reader, browser tests, make run's reduced build
	$(MAKE) --no-print-directory fmt-check cargo-build cargo-test mcap-python SITE_LINT=1 site e2e check-serve

# ---------------------------------------------------------------------------------------------
# Installs (each is a no-op when the tool is already there)

toolchain: ## the pinned Rust toolchain and the wasm32 target
	@rustup toolchain list | grep -q '^$(RUST_TOOLCHAIN)' || \
		rustup toolchain install $(RUST_TOOLCHAIN) --profile minimal -c rustfmt -c clippy
	@rustup target list --installed --toolchain $(RUST_TOOLCHAIN) | grep -q wasm32-unknown-unknown || \
		rustup target add wasm32-unknown-unknown --toolchain $(RUST_TOOLCHAIN)

# Built unoptimised (--debug): 4.5 min of a fresh machine's CI in release, and it only rewrites
# one bundle per build.
wasm-bindgen: ## the wasm-bindgen CLI, same version as the crate
	@[ "$$(wasm-bindgen --version 2>/dev/null)" = "wasm-bindgen $(WASM_BINDGEN_VERSION)" ] || \
		env -u CARGO_TARGET_DIR CARGO_PROFILE_DEV_DEBUG=false cargo install --debug --force wasm-bindgen-cli --version $(WASM_BINDGEN_VERSION)

wasm-opt: ## binaryen's wasm-opt from npm (Debian's v108 breaks the bundle)
	@[ -x $(WASM_OPT) ] || npm install --prefix $(TOOLS_DIR)/binaryen-$(BINARYEN_VERSION) \
		--no-audit --no-fund --loglevel=error binaryen@$(BINARYEN_VERSION)

chromium: ## Debian's Chromium for the browser tests
	@[ -x /usr/bin/chromium ] || { apt-get update -qq && \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium; }

MCAP_VENV := $(TOOLS_DIR)/mcap-venv
mcap-venv: ## the official Python mcap reader (PyPI), an independent check of our recordings
	@[ -x $(MCAP_VENV)/bin/python ] && $(MCAP_VENV)/bin/python -c 'import mcap, mcap_protobuf' 2>/dev/null || { \
		python3 -m venv $(MCAP_VENV) && \
		$(MCAP_VENV)/bin/pip install -q --disable-pip-version-check mcap==1.3.0 mcap-protobuf-support==0.5.3; }

TORCH_VENV := $(TOOLS_DIR)/torch-venv
torch-venv: ## PyTorch from PyPI for the benchmark reference (about 5.4 GB; not needed by run or test)
	@[ -x $(TORCH_VENV)/bin/python ] && $(TORCH_VENV)/bin/python -c 'import torch' 2>/dev/null || { \
		python3 -m venv $(TORCH_VENV) && \
		$(TORCH_VENV)/bin/pip install -q --disable-pip-version-check torch==2.15.0; }

bench-torch: toolchain torch-venv server ## burn's nets against PyTorch on this machine, side by side (release; several minutes)
	$(TARGET)/release/scoopnet bench --compare-torch --python $(TORCH_VENV)/bin/python

e2e-deps: ## the end2end npm packages (Playwright without its browser download)
	@[ end2end/node_modules/.package-lock.json -nt end2end/package-lock.json ] || \
		(cd end2end && npm ci --no-audit --no-fund --loglevel=error)

# ---------------------------------------------------------------------------------------------
# Builds

site: wasm-bindgen site-wasm ## the browser bundle in $(SITE)/pkg (release wasm, wasm-opt'ed); SITE_LINT=1 lints app and frontend as they build
	@mkdir -p $(SITE)/pkg
	@if [ ! $(SITE)/pkg/scoopnet_bg.wasm -nt $(WASM_RAW) ]; then \
		echo "wasm-bindgen + wasm-opt -> $(SITE)/pkg"; \
		rm -rf $(SITE)/pkg.tmp; \
		wasm-bindgen --target web --no-typescript --out-dir $(SITE)/pkg.tmp --out-name scoopnet $(WASM_RAW); \
		$(WASM_OPT) $(WASM_OPT_FLAGS) -o $(SITE)/pkg.tmp/scoopnet_bg.wasm $(SITE)/pkg.tmp/scoopnet_bg.wasm; \
		mv -f $(SITE)/pkg.tmp/* $(SITE)/pkg/ && rmdir $(SITE)/pkg.tmp; \
	fi
	@cp style/main.css $(SITE)/pkg/scoopnet.css
	@# Served gzipped to browsers that accept it (leptos_axum serves FILE.gz beside FILE).
	@for f in scoopnet_bg.wasm scoopnet.js scoopnet.css; do \
		{ [ -f $(SITE)/pkg/$$f.gz ] && [ ! $(SITE)/pkg/$$f -nt $(SITE)/pkg/$$f.gz ]; } || gzip -9 -n -k -f $(SITE)/pkg/$$f; \
	done

site-wasm:
	$(if $(SITE_LINT),$(LINTED)) cargo build -p frontend --target wasm32-unknown-unknown --profile wasm-release

server: ## the server binary with every subcommand, release
	cargo build --release -p scoopnet

server-serve: ## make run's server: the embedded default alone, `serve` profile
	cargo build --profile serve -p scoopnet --no-default-features

server-debug:
	cargo build -p scoopnet --bin scoopnet

wasm-size: site ## print the bundle's size, raw and gzipped
	@printf 'wasm raw %s bytes, gzip %s bytes\n' "$$(stat -c %s $(SITE)/pkg/scoopnet_bg.wasm)" \
		"$$(gzip -9 -c $(SITE)/pkg/scoopnet_bg.wasm | wc -c)"

# ---------------------------------------------------------------------------------------------
# Checks

fmt-check:
	cargo fmt --all -- --check

# `cargo clippy` is `cargo check` with clippy-driver compiling the workspace's own crates. In
# `make test` the same driver compiles them for the build and the tests instead (with the lints
# `cargo clippy -- -D warnings` would pass), so every dependency is compiled once, not once
# checked for clippy and once more built for the tests. `make clippy`/`clippy-wasm` remain for
# a quick look without building.
CLIPPY_DRIVER = $(shell rustup which --toolchain $(RUST_TOOLCHAIN) clippy-driver)
LINTED = RUSTC_WORKSPACE_WRAPPER=$(CLIPPY_DRIVER) CLIPPY_ARGS=-D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__

clippy:
	cargo clippy --workspace --all-targets -- -D warnings

clippy-wasm:
	cargo clippy -p app -p frontend --target wasm32-unknown-unknown -- -D warnings

# One linted build of every target (the server binary included, with the same feature set the
# tests resolve), then the tests reuse it: no dependency is compiled twice. `--timings` leaves
# the build's per-crate times in $(TARGET)/cargo-timings/cargo-timing.html.
cargo-build:
	$(LINTED) cargo build --workspace --all-targets --timings

cargo-test:
	$(LINTED) cargo test --workspace

# `make run`'s server without the features it leaves out, linted (checked, not built: the
# tests build and run everything with every feature).
check-serve:
	$(LINTED) cargo check -p scoopnet --no-default-features

# Our recordings through the official Python reader: the fixture, a fresh recording, and one
# whose recorder was killed with SIGKILL (which must read to the same message count as ours).
MCAP_TMP := $(TARGET)/mcap-check
mcap-python: ## recordings checked by Python's mcap reader (schemas, encodings, decoding)
	@rm -rf $(MCAP_TMP) && mkdir -p $(MCAP_TMP)
	$(TARGET)/debug/scoopnet record sim --actions 3 --seed 5 --out $(MCAP_TMP)/fresh.mcap > /dev/null
	$(MCAP_VENV)/bin/python tests/python/check_mcap.py tests/fixtures/cell1-sim-seed7.mcap $(MCAP_TMP)/fresh.mcap
	@$(TARGET)/debug/scoopnet record sim --realtime --actions 10000 --out $(MCAP_TMP)/killed.mcap > /dev/null 2>&1 & \
		pid=$$!; for i in $$(seq 120); do \
			[ "$$(stat -c %s $(MCAP_TMP)/killed.mcap 2> /dev/null || echo 0)" -gt 1500000 ] && break; sleep 0.5; \
		done; kill -9 $$pid; wait $$pid 2> /dev/null || true
	$(MCAP_VENV)/bin/python tests/python/check_mcap.py --unfinished $(MCAP_TMP)/killed.mcap \
		"$$($(TARGET)/debug/scoopnet record inspect --json $(MCAP_TMP)/killed.mcap | python3 -c 'import json,sys; print(json.load(sys.stdin)["messages"])')"

e2e: ## browser tests against the built server and bundle
	cd end2end && SCOOPNET_BIN=$(TARGET)/debug/scoopnet SCOOPNET_SITE_ROOT=$(SITE) npx playwright test

# ---------------------------------------------------------------------------------------------
# Development

dev: toolchain wasm-bindgen wasm-opt ## rebuild and restart the server whenever a source file changes
	@while true; do \
		$(MAKE) --no-print-directory server-debug site || { sleep 2; continue; }; \
		$(TARGET)/debug/scoopnet serve --addr $(ADDR) --site-root $(SITE) & pid=$$!; \
		stamp=$$(mktemp); \
		until [ -n "$$(find app frontend server style -newer $$stamp -type f -print -quit)" ]; do sleep 1; done; \
		rm -f $$stamp; kill $$pid; wait $$pid || true; \
	done

clean:
	cargo clean
