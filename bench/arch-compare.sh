#!/usr/bin/env bash
# Candidate layouts of the compact CNN (bench/arch-candidates.py, random weights) timed in tract
# (`plyfollow bench estimator`) and onnxruntime 1.32 (bench/densenet/ort_bench.py --members-only),
# one thread each, paired: every round times every candidate in both runtimes, one after the
# other, so all see the same machine. Prints per candidate the medians over the rounds, tract /
# onnxruntime, and tract's time against the shipped layout's.
#
# Usage: bench/arch-compare.sh [RUNS] [ROUNDS] [CANDIDATE ...]
#        (default 300 runs per candidate and round, 5 rounds, every candidate)
set -euo pipefail
cd "$(dirname "$0")/.."
runs="${1:-300}"
rounds="${2:-5}"
shift $(($# < 2 ? $# : 2))
for v in "$runs" "$rounds"; do
    case "$v" in
        '' | *[!0-9]* | 0) echo "error: RUNS and ROUNDS must be positive integers, got '$v'" >&2; exit 2 ;;
    esac
done
py=$(bench/onnxruntime-venv.sh)
train_py=$(training/setup.sh)
out=target/arch-compare
rm -rf "$out" && mkdir -p "$out"
"$train_py" bench/arch-candidates.py "$out/models" "$@" >&2
cargo build --release --quiet -p plyfollow-io --bin plyfollow
names=()
for d in "$out"/models/*/; do names+=("$(basename "$d")"); done
for ((r = 1; r <= rounds; r++)); do
    echo "round $r/$rounds" >&2
    for n in "${names[@]}"; do
        "$py" bench/densenet/ort_bench.py "$out/models/$n" --runs "$runs" --members-only --json "$out/ort-$n-$r.json" >/dev/null 2>&1
        target/release/plyfollow bench estimator --model "$out/models/$n" --runs "$runs" --json >"$out/tract-$n-$r.json" 2>/dev/null
    done
done
"$py" - "$out" "$rounds" "${names[@]}" <<'PY'
import json, statistics, sys
out, rounds, names = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
rows = {}
for n in names:
    for r in range(1, rounds + 1):
        o = json.load(open(f"{out}/ort-{n}-{r}.json"))["results"][0]["median_ms"]
        t = [x["median_ms"] for x in json.load(open(f"{out}/tract-{n}-{r}.json"))["rows"] if x["case"].endswith(" alone")][0]
        rows.setdefault(n, []).append((t, o))
ref = statistics.median(t for t, _ in rows["shipped"]) if "shipped" in rows else None
print("| candidate | tract ms | onnxruntime ms | tract / onnxruntime | tract / shipped layout's tract |")
print("| --- | ---: | ---: | ---: | ---: |")
for n in names:
    t = statistics.median(x for x, _ in rows[n])
    o = statistics.median(y for _, y in rows[n])
    ratio = statistics.median(x / y for x, y in rows[n])
    rel = f"{t / ref:.2f}" if ref else "–"
    print(f"| {n} | {t:.3f} | {o:.3f} | {ratio:.2f} | {rel} |")
print(f"\n(medians over {rounds} rounds of {len(names)} candidates; the ratio is the median of the rounds' ratios)")
PY
