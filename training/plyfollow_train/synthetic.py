"""Tiny synthetic prepared folders in the exact contract format (prepare.toml, inputs.npy,
labels.npy, index.csv, split.csv), for tests and smoke runs. Not a ply simulation: a tilted
depth patch whose distance, tilt and position follow the label, with some missing pixels."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from . import AXES

REST = np.array([0.0, 0.6, 0.0, 0.0, 0.0])
HALF = np.array([0.105, 0.105, 0.105, 0.349, 0.349])
STEP = np.array([0.03, 0.03, 0.03, 0.349 / 4, 0.349 / 4])  # the grid: ±3 steps, ±4 steps


def _toml_axes(v) -> str:
    return "{ " + ", ".join(f"{a} = {float(x)!r}" for a, x in zip(AXES, v)) + " }"


def render(label: np.ndarray, h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """One [1, h, w] depth image (m, 0 = missing) for a label [x, y, z, ry, rz]."""
    x, y, z, ry, rz = label
    u = (np.arange(w) + 0.5) / w - 0.5
    v = (np.arange(h) + 0.5) / h - 0.5
    uu, vv = np.meshgrid(u, v)
    depth = 0.45 + 0.8 * (y - 0.6) + 0.4 * z + 0.25 * np.tan(ry) * uu + 0.25 * np.tan(rz) * vv
    mask = (np.abs(uu - 2.0 * x) < 0.35) & (vv > -0.45 + 1.5 * z)
    depth = np.where(mask, depth + rng.normal(0, 0.001, size=depth.shape), 0.0)
    depth[rng.random(depth.shape) < 0.01] = 0.0
    return depth[None].astype(np.float32)


def make_prepared(folder: str | Path, h: int = 32, w: int = 32, grasps=("g1", "g2"), poses: int = 40,
                  shots: int = 2, seed: int = 0, extra_preprocess: str = "") -> Path:
    """Writes a prepared folder with len(grasps) × poses × shots frames and a split.csv in it
    (test = 1/5 of the (grasp, pose) labels, trainval in 5 parts; fold k validates on part k)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    grid = np.array(list(itertools.product(*[np.arange(-3, 4)] * 3, *[np.arange(-4, 5)] * 2)), np.float64)
    pick = rng.choice(len(grid), size=poses, replace=False)
    labels, index = [], []
    for g in grasps:
        for p in pick:
            lab = REST + grid[p] * STEP
            for s in range(shots):
                index.append((f"frames/{g}/p{p:06d}_s{s}.png", g, int(p), s))
                labels.append(lab)
    n = len(labels)
    labels = np.array(labels, np.float32)
    inputs = np.stack([render(lab, h, w, rng) for lab in labels]).astype(np.float32)
    np.save(folder / "inputs.npy", inputs)
    np.save(folder / "labels.npy", labels)
    with (folder / "index.csv").open("w") as f:
        f.write("row,frame,grasp,pose,shot\n")
        for r, (fr, g, p, s) in enumerate(index):
            f.write(f"{r},{fr},{g},{p},{s}\n")
    lo, hi = REST - HALF, REST + HALF
    (folder / "prepare.toml").write_text(f"""format = 1
dataset = "/synthetic/{folder.name}"
frames = {n}
input_shape = [1, 1, {h}, {w}]
order = ["x", "y", "z", "ry", "rz"]
envelope_min = {_toml_axes(lo)}
envelope_max = {_toml_axes(hi)}
resolution = {_toml_axes(STEP)}
grasps = [{", ".join(f'"{g}"' for g in grasps)}]
generator = "plyfollow_train synthetic"

[preprocess]
min_depth_mm = 250
max_depth_mm = 2000
output_width = {w}
output_height = {h}
{extra_preprocess}""")
    # split by label (grasp, pose)
    keys = sorted({(g, p) for _, g, p, _ in index})
    order = rng.permutation(len(keys))
    n_test = len(keys) // 5
    place = {}
    for i, j in enumerate(order):
        place[keys[j]] = ("test", None) if i < n_test else ("trainval", (i - n_test) % 5)
    with (folder / "split.csv").open("w") as f:
        f.write("row,frame,grasp,pose,set,fold0,fold1,fold2\n")
        for r, (fr, g, p, _) in enumerate(index):
            s, part = place[(g, p)]
            folds = ",,," if part is None else "".join(",val" if part == k else ",train" for k in range(3))
            f.write(f"{r},{fr},{g},{p},{s}{folds}\n")
    return folder
