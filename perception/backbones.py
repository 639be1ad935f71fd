"""Backbones for the attention grasp network, written in plain torch.nn (no torchvision).

Every backbone returns five feature maps ``[F1, F2, F3, F4, F5]``, one after each of its five
down-samplings, so ``F_i`` has stride ``2**i`` against the (padded) input. ``out_channels`` lists
their channel counts. Input height and width must be multiples of 32; the model pads for that.

* ``vgg16``: the paper's backbone, the 13-conv VGG16 stack with its five max-pools; BatchNorm after
  each conv is optional (on by default: no ImageNet weights can be loaded here and VGG without
  BatchNorm trains poorly from scratch).
* ``resnet18``: a ResNet-18-like backbone (basic blocks); at half width (the model's default for
  it) the light backbone for CPU inference: at 480x480 on two CPU cores the full model ran in
  about 60-65 ms against 75-80 ms with MobileNetV2, at the same accuracy from scratch on synthetic
  scenes (no pretrained weights can be loaded here to compare further); full width took 165 ms.
* ``mobilenet_v2``: inverted residual blocks with depthwise 3x3 convs; fewer FLOPs, but on this
  CPU the depthwise convs are memory-bound and slower per FLOP than the ResNet's dense convs.

``width`` multiplies every channel count (tests use tiny widths); ``in_channels`` is 3 for RGB and 5 for
the RGB-D input (colour, normalised depth, depth validity: see `perception.model.depth_channels`).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from cell.core.errors import PerceptionError

__all__ = ["BACKBONES", "MobileNetV2Backbone", "ResNet18Backbone", "VGG16Backbone", "build_backbone"]


def _scaled(channels: int, width: float, divisor: int = 4) -> int:
    """Channel count times ``width``, rounded to a multiple of ``divisor`` (at least ``divisor``)."""
    return max(divisor, round(channels * width / divisor) * divisor)


def conv_bn_relu(
    in_ch: int,
    out_ch: int,
    *,
    kernel: int = 3,
    stride: int = 1,
    groups: int = 1,
    bn: bool = True,
    act: type[nn.Module] = nn.ReLU,
) -> nn.Sequential:
    """Conv (same padding) + optional BatchNorm + activation."""
    layers: list[nn.Module] = [
        nn.Conv2d(in_ch, out_ch, kernel, stride=stride, padding=kernel // 2, groups=groups, bias=not bn)
    ]
    if bn:
        layers.append(nn.BatchNorm2d(out_ch))
    layers.append(act(inplace=True))
    return nn.Sequential(*layers)


class VGG16Backbone(nn.Module):
    """VGG16 conv stack: blocks of (2, 2, 3, 3, 3) 3x3 convs, each block closed by a 2x2 max-pool."""

    _BLOCKS = ((64, 2), (128, 2), (256, 3), (512, 3), (512, 3))

    def __init__(self, *, width: float = 1.0, batch_norm: bool = True, in_channels: int = 3) -> None:
        super().__init__()
        stages = []
        in_ch = in_channels
        out_channels = []
        for ch, n_convs in self._BLOCKS:
            ch = _scaled(ch, width)
            layers: list[nn.Module] = []
            for _ in range(n_convs):
                layers.append(conv_bn_relu(in_ch, ch, bn=batch_norm))
                in_ch = ch
            layers.append(nn.MaxPool2d(2, 2))
            stages.append(nn.Sequential(*layers))
            out_channels.append(ch)
        self.stages = nn.ModuleList(stages)
        self.out_channels: tuple[int, ...] = tuple(out_channels)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """(B, in_channels, H, W) -> [F1..F5], F_i of shape (B, out_channels[i-1], H / 2**i, W / 2**i)."""
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        return feats


class _InvertedResidual(nn.Module):
    """MobileNetV2 block: 1x1 expand, 3x3 depthwise (stride s), 1x1 linear; residual if shapes match."""

    def __init__(self, in_ch: int, out_ch: int, *, stride: int, expand: int) -> None:
        super().__init__()
        hidden = in_ch * expand
        layers: list[nn.Module] = []
        if expand != 1:
            layers.append(conv_bn_relu(in_ch, hidden, kernel=1, act=nn.ReLU6))
        layers += [
            conv_bn_relu(hidden, hidden, stride=stride, groups=hidden, act=nn.ReLU6),
            nn.Conv2d(hidden, out_ch, 1, bias=False),
            nn.BatchNorm2d(out_ch),
        ]
        self.block = nn.Sequential(*layers)
        self.residual = stride == 1 and in_ch == out_ch

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, in, H, W) -> (B, out, H / stride, W / stride)."""
        y = self.block(x)
        return x + y if self.residual else y


class MobileNetV2Backbone(nn.Module):
    """MobileNetV2 feature extractor without its classifier (and without the final 1280-channel conv)."""

    # (expansion t, channels c, repeats n, first stride s), as in the MobileNetV2 paper.
    _SETTINGS = (
        (1, 16, 1, 1),
        (6, 24, 2, 2),
        (6, 32, 3, 2),
        (6, 64, 4, 2),
        (6, 96, 3, 1),
        (6, 160, 3, 2),
        (6, 320, 1, 1),
    )
    # After which setting row each of F1..F5 is taken (strides 2, 4, 8, 16, 32).
    _TAPS = (0, 1, 2, 4, 6)

    def __init__(self, *, width: float = 1.0, in_channels: int = 3) -> None:
        super().__init__()
        in_ch = _scaled(32, width)
        self.stem = conv_bn_relu(in_channels, in_ch, stride=2, act=nn.ReLU6)
        rows = []
        for t, c, n, s in self._SETTINGS:
            out_ch = _scaled(c, width)
            blocks = []
            for i in range(n):
                blocks.append(_InvertedResidual(in_ch, out_ch, stride=s if i == 0 else 1, expand=t))
                in_ch = out_ch
            rows.append(nn.Sequential(*blocks))
        self.rows = nn.ModuleList(rows)
        self.out_channels: tuple[int, ...] = tuple(_scaled(self._SETTINGS[i][1], width) for i in self._TAPS)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """(B, in_channels, H, W) -> [F1..F5], F_i of shape (B, out_channels[i-1], H / 2**i, W / 2**i)."""
        x = self.stem(x)
        feats = []
        for i, row in enumerate(self.rows):
            x = row(x)
            if i in self._TAPS:
                feats.append(x)
        return feats


class _BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 convs with an identity (or 1x1 strided) shortcut."""

    def __init__(self, in_ch: int, out_ch: int, *, stride: int) -> None:
        super().__init__()
        self.conv1 = conv_bn_relu(in_ch, out_ch, stride=stride)
        self.conv2 = nn.Sequential(
            nn.Conv2d(out_ch, out_ch, 3, padding=1, bias=False), nn.BatchNorm2d(out_ch)
        )
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_ch != out_ch:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False), nn.BatchNorm2d(out_ch)
            )
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, in, H, W) -> (B, out, H / stride, W / stride)."""
        return self.relu(self.conv2(self.conv1(x)) + self.shortcut(x))


class ResNet18Backbone(nn.Module):
    """ResNet-18 layout: 7x7/2 stem (F1), max-pool + layer1 (F2), layer2..4 (F3..F5), two blocks each."""

    def __init__(self, *, width: float = 1.0, in_channels: int = 3) -> None:
        super().__init__()
        chs = [_scaled(c, width) for c in (64, 64, 128, 256, 512)]
        self.stem = conv_bn_relu(in_channels, chs[0], kernel=7, stride=2)
        layers = []
        in_ch = chs[0]
        for i, ch in enumerate(chs[1:]):
            stride = 1 if i == 0 else 2
            layers.append(nn.Sequential(_BasicBlock(in_ch, ch, stride=stride), _BasicBlock(ch, ch, stride=1)))
            in_ch = ch
        self.pool = nn.MaxPool2d(3, stride=2, padding=1)
        self.layers = nn.ModuleList(layers)
        self.out_channels: tuple[int, ...] = tuple(chs)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """(B, in_channels, H, W) -> [F1..F5], F_i of shape (B, out_channels[i-1], H / 2**i, W / 2**i)."""
        f1 = self.stem(x)
        x = self.layers[0](self.pool(f1))
        feats = [f1, x]
        for layer in self.layers[1:]:
            x = layer(x)
            feats.append(x)
        return feats


BACKBONES: dict[str, Callable[..., nn.Module]] = {
    "vgg16": VGG16Backbone,
    "mobilenet_v2": MobileNetV2Backbone,
    "resnet18": ResNet18Backbone,
}


def build_backbone(name: str, *, width: float = 1.0, batch_norm: bool = True, in_channels: int = 3) -> nn.Module:
    """Backbone by registry name; ``batch_norm`` only affects ``vgg16`` (the others always use it)."""
    if name not in BACKBONES:
        raise PerceptionError(f"unknown backbone {name!r}; choose one of {sorted(BACKBONES)}")
    if not width > 0:
        raise PerceptionError(f"backbone width multiplier must be > 0, got {width}")
    if in_channels < 1:
        raise PerceptionError(f"backbone in_channels must be >= 1, got {in_channels}")
    if name == "vgg16":
        return VGG16Backbone(width=width, batch_norm=batch_norm, in_channels=in_channels)
    return BACKBONES[name](width=width, in_channels=in_channels)
