#!/usr/bin/env bash
# A model's members in tract (our estimator) against onnxruntime, paired: ROUNDS rounds, each
# timing every member alone on one thread in onnxruntime 1.32 (bench/densenet/ort_bench.py
# --members-only) and then in `plyfollow bench estimator` (release), one after the other, so
# both see the same machine. Prints each round's medians and, per member, the median over the
# rounds of tract / onnxruntime.
#
# onnxruntime and numpy: bench/onnxruntime-venv.sh (target/onnxruntime-venv, the first time).
#
# Usage: bench/member-compare.sh [MODEL_DIR] [RUNS] [ROUNDS]
#        (default models/plyfollow-compact-patch4, 300 runs per member and round, 5 rounds)
set -euo pipefail
cd "$(dirname "$0")/.."
model="${1:-models/plyfollow-compact-patch4}"
runs="${2:-300}"
rounds="${3:-5}"
for v in "$runs" "$rounds"; do
    case "$v" in
        '' | *[!0-9]* | 0) echo "error: RUNS and ROUNDS must be positive integers, got '$v'" >&2; exit 2 ;;
    esac
done
[ -f "$model/model.toml" ] || { echo "error: $model/model.toml: no such model folder" >&2; exit 2; }
py=$(bench/onnxruntime-venv.sh)
cargo build --release --quiet -p plyfollow-io --bin plyfollow
out=target/member-compare
rm -rf "$out" && mkdir -p "$out"
for ((r = 1; r <= rounds; r++)); do
    echo "round $r/$rounds" >&2
    "$py" bench/densenet/ort_bench.py "$model" --runs "$runs" --members-only --json "$out/ort-$r.json" >/dev/null 2>&1
    target/release/plyfollow bench estimator --model "$model" --runs "$runs" --json >"$out/tract-$r.json" 2>/dev/null
done
"$py" - "$out" "$rounds" <<'PY'
import json, statistics, sys
out, rounds = sys.argv[1], int(sys.argv[2])
per = {}
for r in range(1, rounds + 1):
    ort = {x["case"].split(" ")[0]: x["median_ms"] for x in json.load(open(f"{out}/ort-{r}.json"))["results"]}
    tr = {x["case"].split(" ")[0]: x["median_ms"] for x in json.load(open(f"{out}/tract-{r}.json"))["rows"] if x["case"].endswith(" alone")}
    for m in sorted(tr):
        per.setdefault(m, []).append((tr[m], ort[m]))
print("| member | round | tract ms (median) | onnxruntime ms (median) | tract / onnxruntime |")
print("| --- | ---: | ---: | ---: | ---: |")
for m, rows in per.items():
    for i, (t, o) in enumerate(rows, 1):
        print(f"| {m} | {i} | {t:.3f} | {o:.3f} | {t / o:.2f} |")
print()
for m, rows in per.items():
    ratios = [t / o for t, o in rows]
    print(f"{m}: tract {statistics.median(t for t, _ in rows):.3f} ms, onnxruntime "
          f"{statistics.median(o for _, o in rows):.3f} ms (medians over {len(rows)} rounds); "
          f"tract / onnxruntime {statistics.median(ratios):.2f} (median of the rounds' ratios)")
PY
