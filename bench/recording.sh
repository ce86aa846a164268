#!/usr/bin/env bash
# What recording costs and what replay gains, release build:
#  1. the wall-clock SIL demo (follow_demo, the shipped CNN, 30 frames/s of 512×512 depth) with
#     `plyfollow record` beside it in its own process: the file's size, MB per minute, the
#     recorder's CPU (utime + stime from /proc, as a share of one core over its wall time) and
#     the messages it dropped;
#  2. `plyfollow replay --offline` of that recording with the shipped model: × real time;
#  3. the same for a virtual-time recording (`plyfollow-sim demo --virtual-time --record`).
# Usage: bench/recording.sh [SCENARIO]   (default follow_demo; outputs in target/recording-bench/)
set -euo pipefail
cd "$(dirname "$0")/.."
scenario="${1:-follow_demo}"
cargo build --release --quiet -p plyfollow-sim --bin plyfollow-sim -p plyfollow-io --bin plyfollow
bin="${CARGO_TARGET_DIR:-target}/release"
out=target/recording-bench
rm -rf "$out" && mkdir -p "$out"
tck=$(getconf CLK_TCK)

printf '== 1. the wall-clock demo (%s) recorded by a separate plyfollow record\n' "$scenario"
"$bin/plyfollow-sim" demo --scenario "$scenario" --quiet --out "$out/demo" >"$out/demo.log" 2>&1 &
demo=$!
sleep 1.5 # the demo's first participant listens on the embedded default's endpoint
"$bin/plyfollow" record --out "$out/wall.mcap" >"$out/record.log" 2>&1 &
rec=$!
start=$(date +%s.%N)
wait "$demo" || true
sleep 0.5
read -r utime stime < <(awk '{print $14, $15}' "/proc/$rec/stat")
end=$(date +%s.%N)
kill -TERM "$rec"
wait "$rec"
cat "$out/record.log" | grep -v "^$" | sed -n '1,12p'
awk -v u="$utime" -v s="$stime" -v t="$tck" -v a="$start" -v b="$end" -v f="$(stat -c %s "$out/wall.mcap")" 'BEGIN {
  w = b - a; c = (u + s) / t;
  printf "recorder: %.1f s wall, %.2f s CPU = %.1f %% of one core; %.1f MB = %.1f MB/min\n", w, c, 100 * c / w, f / 1e6, f / 1e6 / w * 60 }'

printf '\n== 2. offline replay of the wall-clock recording, shipped model\n'
"$bin/plyfollow" replay --offline "$out/wall.mcap" --config config/sim.toml --enable --plot "$out/wall-replay.png"

printf '\n== 3. a virtual-time recording and its offline replay\n'
"$bin/plyfollow-sim" demo --virtual-time --scenario "$scenario" --out "$out/virtual" --record "$out/virtual.mcap" 2>/dev/null | grep -E "recording:|virtual time:"
"$bin/plyfollow" replay --offline "$out/virtual.mcap" --config config/sim.toml --plot "$out/virtual-replay.png"
