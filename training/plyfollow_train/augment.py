"""Training-time augmentation of depth batches in metres (0 = missing), on the batch's device:

1. a small random roto-translation of the image (the paper's: robustness to small errors in the
   camera's mounting): rotation uniform in ±`max_rotation_deg` about the image centre, shift
   uniform in ±`max_shift_px` on each axis, sampled with NEAREST interpolation and zero padding,
   so every output pixel is one input pixel or 0 = missing: no depth is blended with a missing
   pixel and no new depth values appear. The label is left unchanged: that is an approximation
   that holds only because the motion is small (a few pixels, a few degrees), which is why the
   defaults are small;
2. pepper noise: a fraction uniform in [0, `max_pepper`] of each image's pixels set to 0;
3. Poisson noise on the valid pixels only: d' = Poisson(d·k)/k with k = 1/σ₁², so the noise's
   standard deviation is σ₁·√(d / 1 m), growing with depth; σ₁ is drawn per image uniform in
   [0, `max_poisson_std_1m_m`].

Never flips: a horizontal flip turns +rz into −rz (the paper, Sec. 3.1), so flips are not offered.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F


@dataclass
class AugmentConfig:
    max_rotation_deg: float = 3.0
    max_shift_px: float = 4.0
    max_pepper: float = 0.02
    max_poisson_std_1m_m: float = 0.002

    def as_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def off() -> "AugmentConfig":
        return AugmentConfig(0.0, 0.0, 0.0, 0.0)


def _uniform(n: int, lo: float, hi: float, gen: torch.Generator, device) -> torch.Tensor:
    return torch.rand(n, generator=gen, device=device) * (hi - lo) + lo


def roto_translate(x: torch.Tensor, angle_rad: torch.Tensor, shift_px: torch.Tensor) -> torch.Tensor:
    """Rotates each image of x [B,1,H,W] by angle_rad [B] and shifts it by shift_px [B,2]
    (columns, rows), nearest-neighbour, zeros outside."""
    b, _, h, w = x.shape
    cos, sin = torch.cos(angle_rad), torch.sin(angle_rad)
    # affine_grid works in normalised coordinates [-1, 1]; keep the rotation isotropic in pixels.
    theta = torch.zeros(b, 2, 3, device=x.device, dtype=x.dtype)
    theta[:, 0, 0] = cos
    theta[:, 0, 1] = -sin * h / w
    theta[:, 1, 0] = sin * w / h
    theta[:, 1, 1] = cos
    theta[:, 0, 2] = -2.0 * shift_px[:, 0] / w
    theta[:, 1, 2] = -2.0 * shift_px[:, 1] / h
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    return F.grid_sample(x, grid, mode="nearest", padding_mode="zeros", align_corners=False)


def augment(x: torch.Tensor, cfg: AugmentConfig, gen: torch.Generator) -> torch.Tensor:
    """Augments a batch [B,1,H,W] of depth in metres; returns a new tensor."""
    b = x.shape[0]
    dev = x.device
    if cfg.max_rotation_deg > 0 or cfg.max_shift_px > 0:
        a = _uniform(b, -1, 1, gen, dev) * math.radians(cfg.max_rotation_deg)
        s = (torch.rand(b, 2, generator=gen, device=dev) * 2 - 1) * cfg.max_shift_px
        x = roto_translate(x, a, s)
    if cfg.max_poisson_std_1m_m > 0:
        sigma = _uniform(b, 0, cfg.max_poisson_std_1m_m, gen, dev).view(b, 1, 1, 1)
        k = 1.0 / torch.clamp(sigma, min=1e-6) ** 2          # counts per metre
        noisy = torch.poisson(x * k, generator=gen) / k
        x = torch.where((x > 0) & (sigma > 1e-6), noisy, x)
    if cfg.max_pepper > 0:
        frac = _uniform(b, 0, cfg.max_pepper, gen, dev).view(b, 1, 1, 1)
        keep = torch.rand(x.shape, generator=gen, device=dev) >= frac
        x = x * keep
    return x
