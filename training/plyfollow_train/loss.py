"""The paper's loss (its Eq. 2): mean over the batch of α(ex² + ey² + ez²) + β(eθ² + eγ²).

Units: by default the errors are in NORMALISED units (each axis mapped to [-1, 1] over the
envelope, so one unit is half the envelope's range: 0.105 m on x, y, z and 0.349 rad = 20° on
ry, rz for the paper's envelope); with `units="physical"` they are first scaled back to metres
and radians (the paper's choice, where α and β balance the two units). α weights the three
translations, β the two rotations.
"""

from __future__ import annotations

import torch

LINEAR = slice(0, 3)
ANGULAR = slice(3, 5)


class PlyLoss(torch.nn.Module):
    def __init__(self, alpha: float = 1.0, beta: float = 1.0, units: str = "normalised", scale=None):
        super().__init__()
        if units not in ("normalised", "physical"):
            raise ValueError(f"loss units {units!r}: want normalised or physical")
        if units == "physical" and scale is None:
            raise ValueError("physical loss units need the envelope scale")
        self.alpha, self.beta, self.units = float(alpha), float(beta), units
        s = torch.ones(5) if units == "normalised" else torch.as_tensor(scale, dtype=torch.float32)
        self.register_buffer("scale", s)

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        e = (pred - target) * self.scale
        sq = e * e
        per_sample = self.alpha * sq[:, LINEAR].sum(dim=1) + self.beta * sq[:, ANGULAR].sum(dim=1)
        return per_sample.mean()
