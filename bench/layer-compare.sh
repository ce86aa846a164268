#!/usr/bin/env bash
# Where a member's time goes, layer by layer, in tract (ours: `plyfollow bench estimator
# --profile`) and in onnxruntime 1.32 (its own profiler, bench/densenet/ort_profile.py), both on
# one thread, one after the other on the same machine. tract's nodes are grouped by the ONNX node
# they came from (`/…/Conv.pad`, `.lazyIm2col`, `.matmatmul` → `/…/Conv`); onnxruntime fuses
# some nodes (a Conv and its Relu), so read the rows with that in mind. Both profiles add timing
# overhead per node: their totals are a little above the plain medians of bench/member-compare.sh.
#
# Usage: bench/layer-compare.sh [MODEL_DIR] [RUNS]   (default models/plyfollow-compact-patch4, 300)
set -euo pipefail
cd "$(dirname "$0")/.."
model="${1:-models/plyfollow-compact-patch4}"
runs="${2:-300}"
case "$runs" in '' | *[!0-9]* | 0) echo "error: RUNS must be a positive integer, got '$runs'" >&2; exit 2 ;; esac
[ -f "$model/model.toml" ] || { echo "error: $model/model.toml: no such model folder" >&2; exit 2; }
py=$(bench/onnxruntime-venv.sh)
cargo build --release --quiet -p plyfollow-io --bin plyfollow
out=target/layer-compare
rm -rf "$out" && mkdir -p "$out"
"$py" bench/densenet/ort_profile.py "$model" --runs "$runs" >"$out/ort.json"
target/release/plyfollow bench estimator --model "$model" --runs "$runs" --profile --json >"$out/tract.json" 2>/dev/null
"$py" - "$out" <<'PY'
import collections, json, re, sys
out = sys.argv[1]
ort = json.load(open(f"{out}/ort.json"))
tr = json.load(open(f"{out}/tract.json"))
NORMALISE = "input normalisation (Sub, Div, Greater, Cast, Mul, Concat)"
def layer(name):
    """The model layer a node of either runtime belongs to: a convolution with its ReLU (onnxruntime
    fuses them into one NCHWc node named after the ReLU's output), the head's layers, the pool,
    the in-graph input normalisation, and layout glue (onnxruntime's reorders, the flatten)."""
    m = re.search(r"features\.(\d+)/(Conv|Relu)", name)
    if m:
        k = int(m.group(1)) - (2 if m.group(2) == "Relu" else 0)
        return f"features.{k} Conv + ReLU"
    m = re.search(r"head\.(\d+)/(Gemm|Relu)", name)
    if m:
        k = int(m.group(1)) - (1 if m.group(2) == "Relu" else 0)
        return f"head.{k} Gemm" + (" + ReLU" if k == 1 else "")
    if "GlobalAveragePool" in name:
        return "global average pool"
    if re.fullmatch(r"/(Sub|Div|Greater|Cast|Mul|Concat|depth|Constant)(\.\w+)*", name) or name == "depth":
        return NORMALISE
    return "layout (reorders, flatten)"
t = collections.defaultdict(float)
for o in tr["operators"]:
    t[layer(o["node"])] += o["ms"] * 1e3
o = collections.defaultdict(float)
for n in ort["nodes"]:
    o[layer(n["node"])] += n["us"]
names = sorted(set(t) | set(o), key=lambda k: -(t.get(k, 0)))
print(f"first member, {tr['runs']} runs each; µs per run, one thread")
print()
print("| layer | tract µs | onnxruntime µs | tract / onnxruntime |")
print("| --- | ---: | ---: | ---: |")
for k in names:
    a, b = t.get(k, 0.0), o.get(k, 0.0)
    ratio = f"{a / b:.2f}" if a and b else "–"
    print(f"| {k} | {a:.1f} | {b:.1f} | {ratio} |")
ta, tb = sum(t.values()), sum(o.values())
print(f"| **total** | **{ta:.1f}** | **{tb:.1f}** | **{ta / tb:.2f}** |")
PY
