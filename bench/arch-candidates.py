"""Candidate layouts of the compact CNN, timed before anyone trains them.

Inference time does not depend on the weights, so each candidate is built with random weights,
exported the way training exports (plyfollow_train.export: opset 17, static [1, 1, 96, 96]) and
written as a one-member model folder beside the shipped card (its card with `members` replaced).
bench/arch-compare.sh then times each folder in tract and onnxruntime, paired. Nothing here says
how well a candidate would learn: that takes the recipe (models/recipe.sh) and its evaluation.

Usage (training venv): python bench/arch-candidates.py OUT_DIR [NAME ...]
"""
from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "training"))
from plyfollow_train.export import export_onnx  # noqa: E402
from plyfollow_train.models import CompactNet, DepthModel, build  # noqa: E402

CARD = Path(__file__).resolve().parents[1] / "models" / "plyfollow-compact" / "model.toml"


def cbr(c_in: int, c_out: int, k: int = 3, stride: int = 1, pad: int = 1) -> list[nn.Module]:
    return [nn.Conv2d(c_in, c_out, k, stride=stride, padding=pad, bias=False), nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True)]


class Net(nn.Module):
    """A feature stack of (c_in, c_out, kernel, stride, pad) convolutions, then the shipped pool
    and head: for layouts `CompactNet`'s options cannot express."""

    def __init__(self, convs: list[tuple[int, int, int, int, int]], head: int = 128):
        super().__init__()
        layers: list[nn.Module] = []
        for c_in, c_out, k, s, p in convs:
            layers += cbr(c_in, c_out, k, s, p)
        self.features = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(1)
        c = convs[-1][1]
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(c, head), nn.ReLU(inplace=True), nn.Linear(head, 5))

    def forward(self, x):
        return self.head(self.pool(self.features(x)))


def stages(widths, double_from: int = 1, c_in: int = 2):
    """The shipped pattern: a stride-2 conv per stage, a second 3×3 conv from stage `double_from`."""
    out, c = [], c_in
    for i, w in enumerate(widths):
        out.append((c, w, 3, 2, 1))
        if i >= double_from:
            out.append((w, w, 3, 1, 1))
        c = w
    return out


CANDIDATES = {
    # The shipped layout, random weights: the reference of every ratio.
    "shipped": lambda: build("compact", (96, 96))[0].backbone,
    # The training's `compact-patch4`: a 4×4 stride-4 stem straight to 24² (32 channels: as
    # many as the 2 × 4 × 4 values of a patch), no second conv at 24², the shipped stages after.
    "compact-patch4": lambda: build("compact-patch4", (96, 96))[0].backbone,
    # Fewer channels where the activations are largest.
    "w16-24": lambda: CompactNet(widths=(16, 24, 48, 64, 96)),
    # The shipped widths without the second convolution at 24².
    "single-24": lambda: Net(stages((24, 32, 48, 64, 96), double_from=2)),
    # The training's `compact-patch4-24`: that stem, then a second 3×3 conv at 24².
    "compact-patch4-24": lambda: build("compact-patch4-24", (96, 96))[0].backbone,
    # `compact-patch4` with a 24-channel stem (fewer than a patch's 32 values).
    "patch4-lean": lambda: CompactNet(widths=(48, 64, 96), patch_stem=24),
}


def main() -> int:
    if len(sys.argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    out = Path(sys.argv[1])
    names = sys.argv[2:] or list(CANDIDATES)
    unknown = [n for n in names if n not in CANDIDATES]
    if unknown:
        print(f"error: unknown candidate(s) {', '.join(unknown)}; choose from {', '.join(CANDIDATES)}",
              file=sys.stderr)
        return 2
    card = CARD.read_text()
    if not tomllib.loads(card).get("members"):
        print(f"error: {CARD}: no members list", file=sys.stderr)
        return 2
    torch.manual_seed(0)
    for name in names:
        folder = out / name
        folder.mkdir(parents=True, exist_ok=True)
        model = DepthModel("compact", CANDIDATES[name](), channels=2)
        export_onnx(model, folder / "member-0.onnx", (96, 96))
        lines = [('members = ["member-0.onnx"]' if line.startswith("members =") else line)
                 for line in card.splitlines()]
        (folder / "model.toml").write_text("\n".join(lines) + "\n")
        params = sum(p.numel() for p in model.parameters())
        macs = 0
        x = torch.zeros(1, 2, 96, 96)
        for m in model.backbone.features:
            y = m(x)
            if isinstance(m, nn.Conv2d):
                macs += y.numel() * m.in_channels * m.kernel_size[0] * m.kernel_size[1] // m.groups
            x = y
        print(f"{name}: {params} parameters, {macs / 1e6:.1f} M multiply-adds in the convolutions -> {folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
