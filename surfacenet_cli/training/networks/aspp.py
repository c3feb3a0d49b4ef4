"""Atrous Spatial Pyramid Pooling (DeepLabV3, Chen et al. 2017) and the DeepLabV3 head around it.

Five parallel branches over the backbone features — a 1×1 convolution, three 3×3 atrous
convolutions (rates 12/24/36 in the paper) and global image pooling — are concatenated, projected
by a 1×1 convolution, then refined by a 3×3 convolution (torchvision's ``DeepLabHead`` layout,
which the SurfaceNet authors use with 256 output channels).

The image-pooling branch summarises whatever the network is shown: under tiled capture that is one
tile, so neighbouring tiles get different summaries and the maps change in tile-sized blocks.
``image_pooling=False`` leaves the branch out (four branches); :func:`drop_image_pooling` turns a
state dict with the branch into one without.

A 3×3 atrous branch whose rate is at least the feature map's side never reads the image with its
eight outer taps: they always land in the zero padding, get no gradient and keep their random
initial values. On a larger input (a bigger capture tile) they start reading features, as noise.
:func:`zero_unreached_taps` sets them to zero, which changes nothing at the training size.
:class:`AtrousConv2d` skips those taps' work on such maps (rates 24 and 36 on the 16² features of
a 128² crop: a ninth of the branch's FLOPs, the same output and gradients).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["ASPP", "ASPPHead", "AtrousConv2d", "drop_image_pooling", "zero_unreached_taps"]


class AtrousConv2d(nn.Conv2d):
    """A 3×3 convolution with ``dilation = padding = rate`` (same-size output) that, on feature
    maps whose sides are both at most ``rate``, computes only its centre tap.

    There, each outer tap reads input ``rate`` pixels away from every output pixel, which is
    always zero padding: the full convolution equals a 1×1 convolution with the centre tap, and
    the outer taps' gradients are zero either way. Exported (ONNX) and traced graphs keep the full
    convolution, since they must serve any size. Parameter names are ``nn.Conv2d``'s.
    """

    def __init__(self, in_ch: int, out_ch: int, rate: int, bias: bool = False) -> None:
        super().__init__(in_ch, out_ch, 3, padding=rate, dilation=rate, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        rate = self.dilation[0]
        exporting = torch.onnx.is_in_onnx_export() or torch.jit.is_tracing() or torch.compiler.is_compiling()
        if not exporting and x.shape[-2] <= rate and x.shape[-1] <= rate:
            return F.conv2d(x, self.weight[:, :, 1:2, 1:2], self.bias)
        return super().forward(x)


def _conv_bn_relu(in_ch: int, out_ch: int, kernel: int, dilation: int = 1) -> nn.Sequential:
    pad = dilation * (kernel // 2)
    conv = (AtrousConv2d(in_ch, out_ch, dilation) if kernel == 3 and dilation > 1
            else nn.Conv2d(in_ch, out_ch, kernel, padding=pad, dilation=dilation, bias=False))
    return nn.Sequential(conv, nn.BatchNorm2d(out_ch), nn.ReLU(inplace=True))


class _ImagePooling(nn.Module):
    """Global average pool -> 1×1 conv -> ReLU, broadcast back to the feature size.

    No BatchNorm here (torchvision has one): a BN over 1×1 maps fails for batch 1 in training and
    its statistics over B values are noise. Broadcasting (``expand``) equals bilinear upsampling
    of a 1×1 map and exports to ONNX with dynamic sizes.
    """

    def __init__(self, in_ch: int, out_ch: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_ch, out_ch, 1)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pooled = self.relu(self.conv(x.mean(dim=(2, 3), keepdim=True)))
        return pooled.expand(-1, -1, x.shape[2], x.shape[3])


class ASPP(nn.Module):
    """ASPP: ``(B, in_ch, h, w)`` -> ``(B, out_ch, h, w)``.

    Args:
        rates: dilation rates of the three 3×3 branches (paper: 12, 24, 36 at output stride 8).
        dropout: dropout after the projection (torchvision: 0.5).
        image_pooling: include the global image-pooling branch (DeepLabV3, the paper).
    """

    def __init__(self, in_ch: int, out_ch: int, rates: Sequence[int] = (12, 24, 36), dropout: float = 0.0,
                 image_pooling: bool = True) -> None:
        super().__init__()
        branches: list[nn.Module] = [_conv_bn_relu(in_ch, out_ch, 1)]
        branches += [_conv_bn_relu(in_ch, out_ch, 3, int(rate)) for rate in rates]
        if image_pooling:
            branches.append(_ImagePooling(in_ch, out_ch))
        self.convs = nn.ModuleList(branches)
        self.project = nn.Sequential(
            nn.Conv2d(out_ch * len(branches), out_ch, 1, bias=False),
            nn.BatchNorm2d(out_ch),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.project(torch.cat([branch(x) for branch in self.convs], dim=1))


class ASPPHead(nn.Sequential):
    """ASPP followed by a 3×3 conv-BN-ReLU (DeepLabV3 head without its classifier)."""

    def __init__(self, in_ch: int, out_ch: int, rates: Sequence[int] = (12, 24, 36), dropout: float = 0.0,
                 image_pooling: bool = True) -> None:
        super().__init__(ASPP(in_ch, out_ch, rates, dropout, image_pooling), *_conv_bn_relu(out_ch, out_ch, 3))


def drop_image_pooling(state: Mapping[str, torch.Tensor], prefix: str, num_rates: int) -> dict[str, torch.Tensor]:
    """A state dict of an :class:`ASPP` with image pooling, for the same ASPP without it.

    Removes the pooling branch's weights and the projection's input columns that read it, so
    every other branch keeps its weights. The result equals the original network with the
    pooling branch's output replaced by zeros (in training mode BatchNorm then also absorbs its
    mean contribution).

    Args:
        state: the whole model's state dict.
        prefix: the ASPP module's key prefix, e.g. ``"aspp.0."``.
        num_rates: number of atrous branches (the pooling branch is ``convs.{num_rates + 1}``).

    Raises:
        ValueError: ``state`` has no pooling branch under ``prefix``.
    """
    pool = f"{prefix}convs.{num_rates + 1}."
    if not any(k.startswith(pool) for k in state):
        raise ValueError(f"no image-pooling branch under {pool!r}")
    out = {k: v for k, v in state.items() if not k.startswith(pool)}
    weight = out[f"{prefix}project.0.weight"]
    width = weight.shape[0]
    out[f"{prefix}project.0.weight"] = weight[:, : width * (num_rates + 1)].clone()
    return out


def zero_unreached_taps(state: Mapping[str, torch.Tensor], prefix: str, rates: Sequence[int],
                        feature_size: int) -> tuple[dict[str, torch.Tensor], list[int]]:
    """A state dict whose atrous branches with ``rate >= feature_size`` keep only their centre tap.

    At ``feature_size`` (the training crop / output stride) such a branch's outer taps only ever
    read the zero padding, so the result computes exactly what the original does at that size and
    below; on larger inputs the untrained outer taps no longer add noise.

    Args:
        state: the whole model's state dict.
        prefix: the ASPP module's key prefix, e.g. ``"aspp.0."``.
        rates: the atrous rates, in branch order (branch ``convs.{i + 1}`` has ``rates[i]``).
        feature_size: the smallest side of the feature maps seen in training.

    Returns:
        The new state dict and the rates whose branches were changed.
    """
    out = dict(state)
    changed = []
    for i, rate in enumerate(rates):
        if int(rate) < feature_size:
            continue
        key = f"{prefix}convs.{i + 1}.0.weight"
        weight = out[key]
        if weight.shape[-2:] != (3, 3):
            raise ValueError(f"{key}: expected a 3×3 kernel, got {tuple(weight.shape)}")
        centre_only = torch.zeros_like(weight)
        centre_only[..., 1, 1] = weight[..., 1, 1]
        out[key] = centre_only
        changed.append(int(rate))
    return out, changed
