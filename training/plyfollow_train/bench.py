"""Parameters, ONNX size and onnxruntime single-process latency (batch 1) per architecture."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from .export import check_graph, export_onnx, ort_session
from .models import build, param_count


def bench(archs: list[str], sizes: list[int], runs: int = 30, threads: int = 1, keep: Path | None = None) -> list[dict]:
    import torch
    torch.set_num_threads(1)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        d = keep or Path(tmp)
        d.mkdir(parents=True, exist_ok=True)
        for arch in archs:
            row = {"arch": arch}
            for s in sizes:
                model, _ = build(arch, (s, s), pretrained="none")
                model.set_depth_stats(0.6, 0.1)
                row[f"params_{s}"] = param_count(model)
                path = d / f"{arch}-{s}.onnx"
                export_onnx(model, path, (s, s))
                check_graph(path, (s, s), strict_ops=False)
                sess = ort_session(path, threads)
                x = np.full((1, 1, s, s), 0.6, np.float32)
                for _ in range(3):
                    sess.run(None, {"depth": x})
                t = []
                for _ in range(runs):
                    t0 = time.perf_counter()
                    sess.run(None, {"depth": x})
                    t.append(time.perf_counter() - t0)
                row[f"onnx_mb_{s}"] = path.stat().st_size / 1e6
                row[f"ms_{s}"] = float(np.median(t) * 1000)
            rows.append(row)
            print(f"{arch:12s}" + "  ".join(
                f"  {s}²: {row[f'params_{s}']:>11,d} params {row[f'onnx_mb_{s}']:7.2f} MB {row[f'ms_{s}']:8.2f} ms"
                for s in sizes), flush=True)
    print(f"(onnxruntime, {threads} thread(s), batch 1, median of {runs} runs)")
    return rows
