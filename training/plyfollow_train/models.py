"""The architectures. Every model takes plain depth in metres, [B, 1, H, W], 0 = missing, and
returns [B, 5] in normalised units ([-1, 1] over the envelope). The input normalisation lives
inside the model (so inside the exported graph): the Rust side feeds metres.

- `compact`: ours, for CPU inference in tract; two input channels built in the graph,
  (depth − μ)/σ on valid pixels (0 elsewhere) and the validity mask (depth > 0).
- `compact-patch4`: `compact` with a 4×4 stride-4 stem straight to 24² (32 channels, as many
  as the values of a 2-channel 4×4 patch) in place of its 48² and 24² stages, where tract is
  slowest; `compact-patch4-24` adds a 3×3 conv at 24². Cheaper and a little less accurate than
  `compact` (training/README.md).
- `densenet121` (the paper's), `vgg11_bn`, `resnet18` (its comparison): torchvision, first conv
  replaced by a 1-channel conv (weights = sum over the three ImageNet channels when the ImageNet
  weights are in the local torch hub cache; otherwise random init with a loud warning), head
  replaced by a 5-output linear layer. Their one channel is (depth − μ)/σ, an affine map of the
  metres, so a missing pixel (0 m) stays far from every valid depth (≥ min_depth).

μ, σ: mean and standard deviation of the valid training pixels, fixed before training.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import torch
from torch import nn

ARCHS = ("compact", "compact-patch4", "compact-patch4-24", "densenet121", "vgg11_bn", "resnet18")


class CompactNet(nn.Module):
    """Stride-2 conv+BN+ReLU stages, a second 3×3 conv per stage from the second on, global
    average pooling (any input size) and a small MLP head."""

    def __init__(self, widths=(24, 32, 48, 64, 96), head: int = 128, in_ch: int = 2, patch_stem: int = 0,
                 stem_conv: bool = False):
        """`patch_stem` > 0: a `patch_stem`-channel 4×4 stride-4 stem (no padding) first, with
        a second 3×3 conv at its resolution when `stem_conv`, and every stage after it with its
        second conv."""
        super().__init__()
        layers: list[nn.Module] = []
        c = in_ch
        if patch_stem:
            layers += [nn.Conv2d(c, patch_stem, 4, stride=4, bias=False), nn.BatchNorm2d(patch_stem),
                       nn.ReLU(inplace=True)]
            c = patch_stem
            if stem_conv:
                layers += [nn.Conv2d(c, c, 3, padding=1, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True)]
        for i, w in enumerate(widths):
            layers += [nn.Conv2d(c, w, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True)]
            if i > 0 or patch_stem:
                layers += [nn.Conv2d(w, w, 3, padding=1, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True)]
            c = w
        self.features = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(c, head), nn.ReLU(inplace=True), nn.Linear(head, 5))

    def forward(self, x):
        return self.head(self.pool(self.features(x)))


class DepthModel(nn.Module):
    """Input normalisation + backbone. `channels` = 2: [(d−μ)/σ·valid, valid]; 1: (d−μ)/σ."""

    def __init__(self, arch: str, backbone: nn.Module, channels: int, depth_mean: float = 1.0,
                 depth_std: float = 0.1):
        super().__init__()
        self.arch = arch
        self.channels = channels
        self.register_buffer("depth_mean", torch.tensor(float(depth_mean)))
        self.register_buffer("depth_std", torch.tensor(float(depth_std)))
        self.backbone = backbone

    def set_depth_stats(self, mean: float, std: float) -> None:
        self.depth_mean.fill_(float(mean))
        self.depth_std.fill_(float(std))

    def forward(self, depth):
        z = (depth - self.depth_mean) / self.depth_std
        if self.channels == 2:
            valid = (depth > 0).to(depth.dtype)
            x = torch.cat([z * valid, valid], dim=1)
        else:
            x = z
        return self.backbone(x)


def _warn(msg: str) -> None:
    bar = "!" * 78
    print(f"{bar}\nWARNING: {msg}\n{bar}", file=sys.stderr, flush=True)


def _cached_weights(weights_enum):
    """The ImageNet weights if their file is already in the local torch hub cache, else None.
    Never downloads."""
    w = weights_enum.IMAGENET1K_V1
    path = Path(torch.hub.get_dir()) / "checkpoints" / os.path.basename(w.url)
    return (w, path) if path.is_file() else (None, path)


def _one_channel(conv: nn.Conv2d, pretrained: bool) -> nn.Conv2d:
    new = nn.Conv2d(1, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                    conv.dilation, conv.groups, conv.bias is not None)
    if pretrained:
        with torch.no_grad():
            new.weight.copy_(conv.weight.sum(dim=1, keepdim=True))
            if conv.bias is not None:
                new.bias.copy_(conv.bias)
    return new


def build(arch: str, input_hw: tuple[int, int], pretrained: str = "auto", log=print) -> tuple[DepthModel, dict]:
    """Builds `arch` for inputs of `input_hw`. `pretrained`: auto (ImageNet weights if cached,
    else random with a WARNING), none, require (fail when they are not cached).
    Returns the model and a dict describing what was done (for the card)."""
    if arch not in ARCHS:
        raise ValueError(f"unknown arch {arch!r}; choose one of {', '.join(ARCHS)}")
    if pretrained not in ("auto", "none", "require"):
        raise ValueError(f"pretrained = {pretrained!r}; want auto, none or require")
    info: dict = {"arch": arch}
    if arch == "compact":
        info["init"] = "random (ours, no pretrained weights)"
        return DepthModel(arch, CompactNet(), channels=2), info
    if arch in ("compact-patch4", "compact-patch4-24"):
        info["init"] = "random (ours, no pretrained weights)"
        net = CompactNet(widths=(48, 64, 96), patch_stem=32, stem_conv=arch == "compact-patch4-24")
        return DepthModel(arch, net, channels=2), info

    import torchvision.models as tvm
    enum, ctor = {
        "densenet121": (tvm.DenseNet121_Weights, tvm.densenet121),
        "vgg11_bn": (tvm.VGG11_BN_Weights, tvm.vgg11_bn),
        "resnet18": (tvm.ResNet18_Weights, tvm.resnet18),
    }[arch]
    weights, path = (None, None)
    if pretrained != "none":
        weights, path = _cached_weights(enum)
        if weights is None:
            msg = (f"no ImageNet weights for {arch} at {path} (nothing is downloaded); "
                   f"{arch} starts from RANDOM initialisation. Put the file there (TORCH_HOME "
                   "moves the cache) to start from ImageNet as the paper does.")
            if pretrained == "require":
                raise FileNotFoundError(msg)
            _warn(msg)
    net = ctor(weights=weights)
    used = weights is not None
    info["init"] = f"ImageNet ({path.name}), first conv = sum over RGB" if used else "random (no ImageNet weights)"
    if arch == "densenet121":
        net.features.conv0 = _one_channel(net.features.conv0, used)
        net.classifier = nn.Linear(net.classifier.in_features, 5)
    elif arch == "resnet18":
        net.conv1 = _one_channel(net.conv1, used)
        net.fc = nn.Linear(net.fc.in_features, 5)
    elif arch == "vgg11_bn":
        net.features[0] = _one_channel(net.features[0], used)
        h, w = input_hw[0] // 32, input_hw[1] // 32
        if (h, w) != (7, 7):
            # torchvision's AdaptiveAvgPool2d((7, 7)) cannot be exported statically unless the map
            # is a multiple of 7: flatten the actual map into a new first classifier layer.
            if h < 1 or w < 1:
                raise ValueError(f"vgg11_bn needs inputs of at least 32×32, got {input_hw}")
            net.avgpool = nn.Identity()
            net.classifier[0] = nn.Linear(512 * h * w, net.classifier[0].out_features)
            info["note"] = f"feature map {h}×{w}: classifier's first layer newly initialised"
            log(f"vgg11_bn at {input_hw[0]}×{input_hw[1]}: feature map {h}×{w}, the first classifier "
                "layer is newly initialised (the ImageNet one expects 7×7)")
        net.classifier[-1] = nn.Linear(net.classifier[-1].in_features, 5)
    return DepthModel(arch, net, channels=1), info


def param_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
