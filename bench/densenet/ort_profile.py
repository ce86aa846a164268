"""onnxruntime's own per-node profile of one member of a plyfollow model folder, 1 thread.

Runs the member RUNS times after warm-up with onnxruntime's profiler on and prints, per graph
node, the mean time per run (µs) as JSON: {"runs": N, "nodes": [{"node", "op", "us"}, ...]}.
onnxruntime fuses some nodes (a Conv and its Relu become one); the names are its own.

Usage: ort_profile.py MODEL_DIR [--member 0] [--runs 300] [--warmup 20]
"""
import argparse
import collections
import json
import os
import pathlib
import tempfile
import tomllib

import numpy as np
import onnxruntime as ort


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model_dir", type=pathlib.Path)
    ap.add_argument("--member", type=int, default=0)
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=20)
    args = ap.parse_args()
    card = tomllib.loads((args.model_dir / "model.toml").read_text())
    names = card.get("members") or ["model.onnx"]
    path = args.model_dir / names[args.member]
    inp = card["input"]
    x = np.random.default_rng(0).uniform(0.25, 2.0, inp["shape"]).astype(np.float32)
    feed = {inp["name"]: x}
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    warm = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    for _ in range(args.warmup):
        warm.run(None, feed)
    with tempfile.TemporaryDirectory() as d:
        opts.enable_profiling = True
        opts.profile_file_prefix = os.path.join(d, "ort")
        s = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        for _ in range(args.warmup):
            s.run(None, feed)
        for _ in range(args.runs):
            s.run(None, feed)
        events = json.loads(pathlib.Path(s.end_profiling()).read_text())
    spent = collections.defaultdict(float)
    ops = {}
    for e in events:
        if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time"):
            node = e["name"][: -len("_kernel_time")]
            spent[node] += e["dur"]
            ops[node] = e.get("args", {}).get("op_name", "?")
    # The warm-up runs are in the profile too: share the total over every run.
    n = args.runs + args.warmup
    rows = sorted(({"node": k, "op": ops[k], "us": v / n} for k, v in spent.items()), key=lambda r: -r["us"])
    print(json.dumps({"onnxruntime": ort.__version__, "member": path.name, "runs": n, "nodes": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
