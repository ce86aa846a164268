"""Errors in physical units: mm for x, y, z and the Cartesian E = √(ex² + ey² + ez²) (the
paper's Eq. 1), degrees for ry, rz."""

from __future__ import annotations

import math

import numpy as np

from . import AXES

UNITS = {"x": "mm", "y": "mm", "z": "mm", "ry": "deg", "rz": "deg"}
FACTOR = {"x": 1000.0, "y": 1000.0, "z": 1000.0, "ry": 180.0 / math.pi, "rz": 180.0 / math.pi}


def _r(v) -> float:
    """4 decimals: 0.1 µm / 0.0001° / 0.01 % is plenty."""
    return round(float(v), 4)


def error_stats(pred: np.ndarray, label: np.ndarray, resolution: np.ndarray | None = None) -> dict:
    """pred, label: physical [n, 5] (m, rad). Per axis median, p95 and mean of |error| in mm/deg,
    the fraction of rows whose |error| is below the grid step (when given), E median/p95/mean."""
    pred = np.asarray(pred, np.float64)
    label = np.asarray(label, np.float64)
    err = pred - label
    out: dict = {"rows": int(len(err))}
    for i, a in enumerate(AXES):
        e = np.abs(err[:, i]) * FACTOR[a]
        u = UNITS[a]
        out[f"{a}_median_{u}"] = _r(np.median(e))
        out[f"{a}_p95_{u}"] = _r(np.percentile(e, 95))
        out[f"{a}_mean_{u}"] = _r(e.mean())
        if resolution is not None and resolution[i] > 0:
            out[f"{a}_within_resolution"] = _r(np.mean(np.abs(err[:, i]) < resolution[i]))
    cart = np.sqrt((err[:, :3] ** 2).sum(axis=1)) * 1000.0
    out["E_median_mm"] = _r(np.median(cart))
    out["E_p95_mm"] = _r(np.percentile(cart, 95))
    out["E_mean_mm"] = _r(cart.mean())
    return out


def short(stats: dict) -> str:
    """One line of medians."""
    return (" ".join(f"{a} {stats[f'{a}_median_{UNITS[a]}']:.1f}" for a in AXES[:3]) + " mm, "
            + " ".join(f"{a} {stats[f'{a}_median_{UNITS[a]}']:.2f}" for a in AXES[3:]) + " deg, "
            + f"E {stats['E_median_mm']:.1f} mm (p95 {stats['E_p95_mm']:.1f})")
