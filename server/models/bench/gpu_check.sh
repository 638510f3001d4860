#!/usr/bin/env bash
# The GPU check of issue 16, for a machine with a GPU: builds scoopnet with a GPU backend of
# burn, then prints, as JSON:
#   1. 2,000 Adam steps of the paper-size scoop & dump-net on the training device:
#      samples/s and the estimated time of the paper profile's 130k steps (the goal on an
#      H100: <= 30 min);
#   2. `scoopnet experiment --profile paper --dry-run --json`: every stage's estimate;
#   3. `scoopnet bench --json` (the CPU-side figures, for reference).
# Usage (from the repository root): server/models/bench/gpu_check.sh [STEPS] [FEATURE]
#   FEATURE: `cuda` (default where `nvidia-smi` works; needs GitHub reachable at build time
#   for CubeCL's LLVM bundle) or `gpu` (wgpu on Vulkan; needs the Vulkan loader and driver).
set -euo pipefail
steps="${1:-2000}"
if [ -n "${2:-}" ]; then
  feature="$2"
elif nvidia-smi >/dev/null 2>&1; then
  feature=cuda
else
  feature=gpu
fi
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
cargo build --release -p scoopnet --features "$feature"
bin="${CARGO_TARGET_DIR:-target}/release/scoopnet"
"$bin" bench --train-steps "$steps" --json
"$bin" experiment --profile paper --dry-run --json
"$bin" bench --json
