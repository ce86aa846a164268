#!/usr/bin/env bash
# Throughput of synthetic dataset generation (plyfollow-sim dataset), release build.
# Usage: bench/sim-dataset.sh [FRACTION] [THREADS]   (defaults: 0.004 of the paper's grid, all cores)
# Prints frames, seconds and frames per second for one grasp configuration, 2 shots per pose.
set -euo pipefail
cd "$(dirname "$0")/.."
fraction="${1:-0.004}"
threads="${2:-0}"
cargo build --release -q -p plyfollow-sim --bin plyfollow-sim
out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT
start=$(date +%s.%N)
./target/release/plyfollow-sim dataset --config config/sim.toml --out "$out" --fraction "$fraction" \
  --grasps g5 --shots 2 --threads "$threads" --quiet
end=$(date +%s.%N)
frames=$(($(wc -l < "$out/labels.csv") - 1))
bytes=$(du -sb "$out/frames" | cut -f1)
awk -v f="$frames" -v s0="$start" -v s1="$end" -v b="$bytes" -v t="$threads" \
  'BEGIN { s = s1 - s0; printf "frames %d, %.1f s, %.1f frames/s (threads %s), %.0f kB per frame\n", f, s, f / s, t, b / f / 1000 }'
