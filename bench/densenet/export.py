"""Export a random-weight DenseNet-121 ensemble (the paper's variant) as a plyfollow model folder.

The paper's changes to torchvision's densenet121: the first convolution takes one depth channel
(Conv2d(1, 64, 7, stride 2, padding 3, bias=False)) and the classifier gives the five deformation
parameters (Linear(1024, 5)). Weights are random, seeded per member (member i: seed i), so the
folder is for timing only: its outputs mean nothing.

Each member is exported with the legacy TorchScript exporter (opset 17, static input
"depth" [1, 1, 224, 224], which tract loads) and checked with onnxruntime against torch.

Usage: export.py OUT_DIR [--members 3] [--tolerance 1e-4]
Writes OUT_DIR/member-0.onnx ... member-{n-1}.onnx and OUT_DIR/model.toml (our card format,
see io/src/estimator.rs ModelCard).
"""
import argparse
import pathlib
import sys
import warnings

import numpy as np
import onnxruntime as ort
import torch
import torchvision

INPUT_NAME = "depth"
OUTPUT_NAME = "deformation"
SHAPE = (1, 1, 224, 224)


def build(seed: int) -> torch.nn.Module:
    torch.manual_seed(seed)
    model = torchvision.models.densenet121(weights=None)
    model.features.conv0 = torch.nn.Conv2d(1, 64, 7, stride=2, padding=3, bias=False)
    model.classifier = torch.nn.Linear(1024, 5)
    return model.eval()


def export(model: torch.nn.Module, path: pathlib.Path) -> None:
    dummy = torch.zeros(SHAPE, dtype=torch.float32)
    with torch.no_grad(), warnings.catch_warnings():
        # The legacy exporter is chosen on purpose (static graph, loads in tract).
        warnings.filterwarnings("ignore", message=".*legacy TorchScript-based ONNX export.*")
        torch.onnx.export(
            model,
            (dummy,),
            str(path),
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            opset_version=17,
            dynamo=False,
        )


def check(model: torch.nn.Module, path: pathlib.Path, seed: int) -> tuple[float, np.ndarray]:
    """Max |onnxruntime - torch| on a random depth image (0.25-2.0 m, seeded), and torch's output."""
    x = np.random.default_rng(1000 + seed).uniform(0.25, 2.0, SHAPE).astype(np.float32)
    with torch.no_grad():
        want = model(torch.from_numpy(x)).numpy()
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    got = sess.run(None, {INPUT_NAME: x})[0]
    if got.shape != (1, 5):
        raise SystemExit(f"{path.name}: output shape {got.shape}, expected (1, 5)")
    return float(np.max(np.abs(got - want))), want


def card(n: int) -> str:
    members = ", ".join(f'"member-{i}.onnx"' for i in range(n))
    return f"""# Written by bench/densenet/export.py: torchvision densenet121 with the paper's changes
# (1-channel first convolution, Linear(1024, 5) classifier), random weights seeded per member.
# For timing only: the outputs mean nothing.
name = "densenet121-random"
description = "DenseNet-121 (paper variant), random weights, {n} member(s), seeds 0..{n - 1}; benchmark only"
members = [{members}]

[input]
name = "{INPUT_NAME}"
shape = [{", ".join(str(d) for d in SHAPE)}]
dtype = "f32"
unit = "m"

[output]
order = ["x", "y", "z", "ry", "rz"]
scale = [1.0, 1.0, 1.0, 1.0, 1.0]
offset = [0.0, 0.0, 0.0, 0.0, 0.0]

[preprocess]
min_depth_mm = 250
max_depth_mm = 2000
output_width = 224
output_height = 224
robot_side_px = [256.0, 511.0]
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out_dir", type=pathlib.Path)
    ap.add_argument("--members", type=int, default=3)
    ap.add_argument("--tolerance", type=float, default=1e-4)
    args = ap.parse_args()
    if args.members < 1:
        ap.error("--members must be at least 1")
    out = args.out_dir
    out.mkdir(parents=True, exist_ok=True)
    print(f"torch {torch.__version__}, torchvision {torchvision.__version__}, onnxruntime {ort.__version__}")
    failed = False
    for i in range(args.members):
        model = build(seed=i)
        path = out / f"member-{i}.onnx"
        export(model, path)
        diff, want = check(model, path, seed=i)
        ok = diff <= args.tolerance
        failed |= not ok
        print(f"{path}: seed {i}, {path.stat().st_size / 1e6:.1f} MB, "
              f"max |onnxruntime - torch| = {diff:.2e} {'ok' if ok else 'FAIL'} "
              f"(torch output {np.array2string(want[0], precision=4)})")
    if failed:
        print(f"error: a member differs from torch by more than {args.tolerance:g}", file=sys.stderr)
        return 1
    # The card last: its presence marks a complete folder.
    (out / "model.toml").write_text(card(args.members))
    print(f"wrote {out / 'model.toml'} ({args.members} members)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
