#!/usr/bin/env bash
# What `plyfollow run` costs on the edge PC: its CPU per thread and its memory, measured the
# way the edge-efficiency issue did. `plyfollow-sim serve` (the emulated UR controller, the ply,
# the camera, the person on follow_demo) in one process, `plyfollow run --config
# config/sim.toml` (perception with the shipped ensemble, control at 125 Hz, the UR bridge) in
# another, the operator enabled, then SECONDS of follow_demo; CPU from /proc/<pid>/task/*/stat
# (utime + stime) at the start and the end of the window, summed per thread name, as a share of
# one core; memory from /proc/<pid>/status (VmRSS at the end, VmHWM the peak).
#
# Usage: [CONFIG=file] [BIN_DIR=dir] bench/edge-cpu.sh [SECONDS]   (default config/sim.toml, 20 s;
# release builds of this checkout, or the plyfollow and plyfollow-sim binaries in BIN_DIR, e.g. an
# older build to compare with; Zenoh in peer mode on loopback)
set -euo pipefail
cd "$(dirname "$0")/.."
seconds="${1:-20}"
config="${CONFIG:-config/sim.toml}"
if [ -n "${BIN_DIR:-}" ]; then
    bin="$BIN_DIR"
else
    cargo build --release --quiet -p plyfollow-sim --bin plyfollow-sim
    cargo build --release --quiet -p plyfollow-io --bin plyfollow
    bin="${CARGO_TARGET_DIR:-target}/release"
fi
out=target/edge-cpu
rm -rf "$out" && mkdir -p "$out"

cleanup() { kill "${run_pid:-}" "${sim_pid:-}" 2>/dev/null || true; wait 2>/dev/null || true; }
trap cleanup EXIT

# The nodes first (the bridge retries the Modbus link, perception loads the model), then the
# cell: follow_demo's person holds still for 2 s from the cell's start, the time to enable.
"$bin/plyfollow" run --config "$config" >"$out/run.log" 2>&1 &
run_pid=$!
sleep 3
"$bin/plyfollow-sim" serve --config "$config" --scenario follow_demo >"$out/sim.log" 2>&1 &
sim_pid=$!
# The nodes need a moment to load the model and see the robot: enable until the control node
# says it follows (an enable before the first estimate is refused, and the person would walk
# off with the ply).
enabled=0
for _ in $(seq 1 30); do
    "$bin/plyfollow" operator --wait 0.3 enable >"$out/operator.log" 2>&1 || true
    if grep -qE '^control: (following|holding)' "$out/operator.log"; then enabled=1; break; fi
done
if [ "$enabled" -ne 1 ]; then
    echo "edge-cpu: the control node did not follow:" >&2
    cat "$out/operator.log" >&2
    exit 1
fi

# utime + stime (clock ticks) per thread name of a process, as "name ticks" lines.
ticks() {
    for stat in /proc/"$1"/task/*/stat; do
        # The name is in parentheses and may hold spaces; the fields after it are fixed.
        line=$(cat "$stat" 2>/dev/null) || continue
        name=${line#*(}; name=${name%)*}; name=${name// /_}
        rest=${line##*) }
        # shellcheck disable=SC2086
        set -- $rest
        echo "$name ${12} ${13}"
    done | awk '{t[$1] += $2 + $3} END {for (n in t) print n, t[n]}'
}

hz=$(getconf CLK_TCK)
ticks "$run_pid" >"$out/before.txt"
start=$(date +%s.%N)
sleep "$seconds"
ticks "$run_pid" >"$out/after.txt"
end=$(date +%s.%N)
rss=$(awk '/VmRSS/ {print $2}' /proc/"$run_pid"/status)
hwm=$(awk '/VmHWM/ {print $2}' /proc/"$run_pid"/status)

echo "plyfollow run, ${seconds} s of follow_demo against plyfollow-sim serve (% of one core, per thread name):"
awk -v hz="$hz" -v t0="$start" -v t1="$end" '
    NR == FNR {b[$1] = $2; next}
    {d = $2 - b[$1]; if (d > 0) {s[$1] = d; total += d}}
    END {
        wall = t1 - t0
        for (n in s) printf "%.1f %s\n", 100 * s[n] / hz / wall, n
        printf "%.1f %s\n", 100 * total / hz / wall, "(total)"
    }' "$out/before.txt" "$out/after.txt" | sort -rn | awk '{printf "  %-24s %6.1f %%\n", $2, $1}'
echo "memory: VmRSS $((rss / 1024)) MB, peak (VmHWM) $((hwm / 1024)) MB"
echo "operator: $(tail -n 1 "$out/operator.log")"
