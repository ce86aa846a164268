#!/usr/bin/env bash
# The two control laws side by side: every scenario in virtual time with the shipped CNN
# (config/sim.toml, seed 1: deterministic, the same numbers on every run on one machine), once
# with `core.law = "proportional"` (the paper's) and once with "predictive", then one Markdown
# table: the true deformation's distance from rest per axis (median / p95 / max), faults, the
# largest command. The README's comparison table is this script's output.
# Usage: bench/laws.sh [SCENARIO …]   (default: all but stand_still; outputs in target/laws/)
# BIN=target/debug uses an existing debug build instead of building the release one.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${BIN:-}" ]; then
    cargo build --release --quiet -p plyfollow-sim --bin plyfollow-sim
    BIN="${CARGO_TARGET_DIR:-target}/release"
fi
out=target/laws
rm -rf "$out" && mkdir -p "$out"
scenarios=("$@")
if [ ${#scenarios[@]} -eq 0 ]; then
    scenarios=(follow_demo wander step_back step_forward sideways lift_lower turn stop_and_go random_walk)
fi
for s in "${scenarios[@]}"; do
    printf '== %s\n' "$s" >&2
    "$BIN/plyfollow-sim" demo --virtual-time --law both --scenario "$s" --out "$out/$s" >"$out/$s.log" 2>&1 \
        || { cat "$out/$s.log" >&2; exit 1; }
done
# One table: the header once, then every scenario's two rows.
first=1
for s in "${scenarios[@]}"; do
    if [ $first -eq 1 ]; then head -n 2 "$out/$s/compare-$s.md"; first=0; fi
    tail -n +3 "$out/$s/compare-$s.md"
done | tee "$out/laws.md"
echo "plots: $out/<scenario>/demo-<scenario>-laws.png" >&2
