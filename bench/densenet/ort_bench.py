"""onnxruntime baseline for a plyfollow model folder (model.toml + members), CPU only.

Times, on one fixed random input (numpy seed 0, 0.25-2.0 m) after warm-up runs:
  - one member, intra_op_num_threads = 1 and = 2;
  - all members one after the other, 2 intra-op threads each (the fair "same members" baseline
    for our estimator; with onnxruntime's default spin-waiting and without it), and 1 thread each;
  - all members at once, one Python thread per session, 1 intra-op thread each
    (onnxruntime releases the GIL while it runs).
Prints min / median / p99 latency in ms and frames/s (1000 / median) as a Markdown table.

With --members-only: each member alone on 1 intra-op thread, nothing else (the pairing
bench/member-compare.sh alternates with plyfollow's estimator).

Usage: ort_bench.py MODEL_DIR [--runs 50] [--warmup 5] [--json FILE|-] [--members-only]
"""
import argparse
import json
import os
import pathlib
import sys
import threading
import time
import tomllib

import numpy as np
import onnxruntime as ort


def session(path: pathlib.Path, threads: int, spin: bool = True) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    if not spin:
        # Each session has its own pool whose threads spin after a run: with several
        # sessions run one after the other on 2 cores, the idle pools steal the next one's CPU.
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def summarise(name: str, members: int, times_s: list[float]) -> dict:
    t = np.sort(np.asarray(times_s) * 1e3)
    p99 = float(t[min(len(t) - 1, int(np.ceil(0.99 * len(t))) - 1)])
    med = float(np.median(t))
    return {"case": name, "members": members, "runs": len(t), "min_ms": float(t[0]),
            "median_ms": med, "p99_ms": p99, "frames_per_s": 1e3 / med}


def time_serial(sessions, feed, runs: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        for s in sessions:
            s.run(None, feed)
    out = []
    for _ in range(runs):
        t = time.perf_counter()
        for s in sessions:
            s.run(None, feed)
        out.append(time.perf_counter() - t)
    return out


def time_parallel(sessions, feed, runs: int, warmup: int) -> list[float]:
    """One persistent Python thread per session; each frame starts all and waits for all."""
    n = len(sessions)
    start = threading.Barrier(n + 1)
    done = threading.Barrier(n + 1)
    stop = False

    def worker(s):
        while True:
            start.wait()
            if stop:
                return
            s.run(None, feed)
            done.wait()

    threads = [threading.Thread(target=worker, args=(s,), daemon=True) for s in sessions]
    for th in threads:
        th.start()
    out = []
    for i in range(warmup + runs):
        t = time.perf_counter()
        start.wait()
        done.wait()
        if i >= warmup:
            out.append(time.perf_counter() - t)
    stop = True
    start.wait()
    for th in threads:
        th.join()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model_dir", type=pathlib.Path)
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON ('-': stdout)")
    ap.add_argument("--members-only", action="store_true", help="only each member alone, 1 thread")
    args = ap.parse_args()

    card = tomllib.loads((args.model_dir / "model.toml").read_text())
    names = card.get("members") or ["model.onnx"]
    paths = [args.model_dir / m for m in names]
    inp = card["input"]
    x = np.random.default_rng(0).uniform(0.25, 2.0, inp["shape"]).astype(np.float32)
    feed = {inp["name"]: x}
    n = len(paths)
    print(f"onnxruntime {ort.__version__}, numpy {np.__version__}, {os.cpu_count()} CPUs, "
          f"model {card['name']} ({n} member(s)), {args.runs} runs after {args.warmup} warm-up",
          file=sys.stderr)

    rows = []
    if args.members_only:
        for p in paths:
            s = session(p, 1)
            rows.append(summarise(f"{p.name} alone, 1 thread", 1, time_serial([s], feed, args.runs, args.warmup)))
    for threads in (() if args.members_only else (1, 2)):
        s = session(paths[0], threads)
        rows.append(summarise(f"one member, {threads} thread(s)", 1,
                              time_serial([s], feed, args.runs, args.warmup)))
    for threads, spin in (() if args.members_only else ((2, True), (2, False), (1, True))):
        ss = [session(p, threads, spin) for p in paths]
        label = "" if threads == 1 else (", spinning" if spin else ", no spinning")
        rows.append(summarise(f"{n} members serial, {threads} thread(s) each{label}", n,
                              time_serial(ss, feed, args.runs, args.warmup)))
        del ss
    if n > 1 and not args.members_only:
        ss = [session(p, 1) for p in paths]
        rows.append(summarise(f"{n} members in {n} Python threads, 1 thread each", n,
                              time_parallel(ss, feed, args.runs, args.warmup)))

    print("| onnxruntime case | members | min ms | median ms | p99 ms | frames/s |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(f"| {r['case']} | {r['members']} | {r['min_ms']:.1f} | {r['median_ms']:.1f} | "
              f"{r['p99_ms']:.1f} | {r['frames_per_s']:.1f} |")
    if args.json:
        doc = json.dumps({"onnxruntime": ort.__version__, "cpus": os.cpu_count(),
                          "model": card["name"], "runs": args.runs, "results": rows}, indent=2)
        if args.json == "-":
            print(doc)
        else:
            pathlib.Path(args.json).write_text(doc + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
