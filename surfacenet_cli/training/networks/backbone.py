"""ResNet backbone with atrous (dilated) convolutions, as DeepLabV3 uses it.

Parameter names follow torchvision's ``resnet18/34/50/101`` (``conv1``, ``bn1``, ``layer1.0.conv1``,
``layer1.0.downsample.0`` ...), so a torchvision-format ImageNet ``state_dict`` loads into
:class:`ResNet` with strict key matching (its ``fc.*`` classifier keys are dropped). torchvision is
not a dependency: the blocks are written here.

Output stride 8 follows torchvision's ``replace_stride_with_dilation=[False, True, True]``: layer3
and layer4 keep stride 1 and dilate their 3×3 convolutions by 2 and 4 instead (the first block of
each dilated stage still uses the previous stage's dilation), so a 256² input gives 32² features.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from torch import nn

from ...errors import ModelError

__all__ = ["BasicBlock", "Bottleneck", "BLOCKS", "ResNet", "load_torchvision_weights"]


def _conv3x3(in_ch: int, out_ch: int, stride: int = 1, dilation: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=dilation, dilation=dilation, bias=False)


class BasicBlock(nn.Module):
    """Two 3×3 convolutions with an identity (or 1×1 projection) shortcut (ResNet-18/34).

    Unlike torchvision's, this block accepts ``dilation > 1`` (both convolutions are dilated).
    """

    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None,
                 dilation: int = 1, previous_dilation: int | None = None) -> None:
        super().__init__()
        first = dilation if previous_dilation is None else previous_dilation
        self.conv1 = _conv3x3(inplanes, planes, stride, first)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(planes, planes, 1, dilation)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """1×1 reduce, 3×3 (strided, dilated), 1×1 expand ×4, with a shortcut (ResNet-50/101, v1.5:
    the stride sits on the 3×3 convolution, as in torchvision)."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None,
                 dilation: int = 1, previous_dilation: int | None = None) -> None:
        super().__init__()
        first = dilation if previous_dilation is None else previous_dilation
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = _conv3x3(planes, planes, stride, first)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * self.expansion, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


#: block name -> class.
BLOCKS: dict[str, type[nn.Module]] = {"basic": BasicBlock, "bottleneck": Bottleneck}


class ResNet(nn.Module):
    """ResNet trunk (no classifier) at output stride 8.

    Args:
        block: ``"basic"`` (ResNet-18/34) or ``"bottleneck"`` (ResNet-50/101).
        layers: blocks per stage, e.g. ``(3, 4, 23, 3)`` for ResNet-101.
        widths: planes per stage (torchvision: ``(64, 128, 256, 512)``); a bottleneck stage outputs
            ``4 × planes`` channels.
        stem: channels of the 7×7 stride-2 stem (torchvision: 64).

    Shape:
        ``(B, C, H, W)`` -> ``(B, out_channels, H/8, W/8)`` for H, W multiples of 8.
    """

    def __init__(self, block: str, layers: Sequence[int], widths: Sequence[int], stem: int = 64) -> None:
        super().__init__()
        if block not in BLOCKS:
            raise ValueError(f"unknown block {block!r}; valid blocks: {', '.join(BLOCKS)}")
        if len(layers) != 4 or len(widths) != 4:
            raise ValueError(f"layers and widths need 4 stages, got {list(layers)} and {list(widths)}")
        cls = BLOCKS[block]
        self.inplanes = stem
        self.dilation = 1
        self.conv1 = nn.Conv2d(3, stem, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(stem)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        self.layer1 = self._make_layer(cls, widths[0], layers[0], stride=1, dilate=False)
        self.layer2 = self._make_layer(cls, widths[1], layers[1], stride=2, dilate=False)
        self.layer3 = self._make_layer(cls, widths[2], layers[2], stride=2, dilate=True)
        self.layer4 = self._make_layer(cls, widths[3], layers[3], stride=2, dilate=True)
        self.stem_channels = stem
        self.layer1_channels = widths[0] * cls.expansion
        self.out_channels = widths[3] * cls.expansion
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        # Zero-init the last BN of each residual branch: every block starts as the identity, which
        # makes training from scratch markedly more stable (Goyal et al. 2017).
        for m in self.modules():
            if isinstance(m, Bottleneck):
                nn.init.zeros_(m.bn3.weight)
            elif isinstance(m, BasicBlock):
                nn.init.zeros_(m.bn2.weight)

    def _make_layer(self, cls: type[nn.Module], planes: int, blocks: int, stride: int, dilate: bool) -> nn.Sequential:
        previous_dilation = self.dilation
        if dilate:
            self.dilation *= stride
            stride = 1
        downsample = None
        if stride != 1 or self.inplanes != planes * cls.expansion:
            downsample = nn.Sequential(
                nn.Conv2d(self.inplanes, planes * cls.expansion, 1, stride=stride, bias=False),
                nn.BatchNorm2d(planes * cls.expansion),
            )
        modules = [cls(self.inplanes, planes, stride, downsample, self.dilation, previous_dilation)]
        self.inplanes = planes * cls.expansion
        modules += [cls(self.inplanes, planes, 1, None, self.dilation) for _ in range(1, blocks)]
        return nn.Sequential(*modules)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))

    def forward_pyramid(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The trunk's output and the two finer feature maps the decoder's encoder skips read.

        Shape:
            ``(B, C, H, W)`` -> ``(B, stem, H/2, W/2)`` (the stem after its ReLU, before the max
            pool), ``(B, layer1_channels, H/4, W/4)`` (layer1's output) and
            ``(B, out_channels, H/8, W/8)`` (what :meth:`forward` returns, computed the same way).
        """
        half = self.relu(self.bn1(self.conv1(x)))
        quarter = self.layer1(self.maxpool(half))
        return half, quarter, self.layer4(self.layer3(self.layer2(quarter)))


def load_torchvision_weights(backbone: ResNet, path: str | Path) -> None:
    """Load a torchvision-format ResNet ``state_dict`` file into ``backbone`` (strict on its keys).

    Accepts a bare state_dict or one wrapped under ``state_dict`` / ``model``; drops ``fc.*`` and a
    DistributedDataParallel ``module.`` prefix. Raises :class:`ModelError` naming the file and the
    missing, unexpected or mis-shaped keys.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: backbone weights file not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt files
        raise ModelError(f"{path}: cannot read backbone weights ({exc.__class__.__name__}: {exc})") from None
    for wrapper in ("state_dict", "model"):
        if isinstance(state, dict) and isinstance(state.get(wrapper), dict):
            state = state[wrapper]
    if not isinstance(state, dict):
        raise ModelError(f"{path}: backbone weights must be a state_dict, got {type(state).__name__}")
    state = {k.removeprefix("module."): v for k, v in state.items() if not k.removeprefix("module.").startswith("fc.")}
    own = backbone.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise ModelError(
            f"{path}: backbone weights do not match the {type(backbone).__name__} "
            f"(missing {len(missing)}: {', '.join(missing[:4])}; unexpected {len(unexpected)}: "
            f"{', '.join(unexpected[:4])})"
        )
    wrong = [k for k in own if tuple(own[k].shape) != tuple(state[k].shape)]
    if wrong:
        k = wrong[0]
        raise ModelError(
            f"{path}: backbone weight shapes do not match ({len(wrong)} keys, e.g. {k}: file "
            f"{tuple(state[k].shape)} vs model {tuple(own[k].shape)}); is this the right ResNet depth?"
        )
    backbone.load_state_dict(state, strict=True)
