#!/usr/bin/env bash
# The GPU check of issue 16, for a machine with an NVIDIA GPU and the CUDA driver: builds
# scoopnet with burn's CUDA backend (`--features gpu`), then prints, as JSON lines,
#   1. `scoopnet bench --json` (the CPU-side figures, for reference), and
#   2. 2,000 Adam steps of the paper-size scoop & dump-net on the GPU: samples/s and the
#      estimated time of the paper profile's 130k steps (the goal on an H100: <= 30 min).
# Usage (from the repository root): server/models/bench/gpu_check.sh [STEPS]
set -euo pipefail
steps="${1:-2000}"
cargo build --release -p scoopnet --features gpu
bin=target/release/scoopnet
[ -x "$bin" ] || bin="${CARGO_TARGET_DIR:-target}/release/scoopnet"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
"$bin" bench --train-steps "$steps" --json
"$bin" bench --json
