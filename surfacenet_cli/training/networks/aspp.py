"""Atrous Spatial Pyramid Pooling (DeepLabV3, Chen et al. 2017) and the DeepLabV3 head around it.

Five parallel branches over the backbone features — a 1×1 convolution, three 3×3 atrous
convolutions (rates 12/24/36 in the paper) and global image pooling — are concatenated, projected
by a 1×1 convolution, then refined by a 3×3 convolution (torchvision's ``DeepLabHead`` layout,
which the SurfaceNet authors use with 256 output channels).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["ASPP", "ASPPHead"]


def _conv_bn_relu(in_ch: int, out_ch: int, kernel: int, dilation: int = 1) -> nn.Sequential:
    pad = dilation * (kernel // 2)
    return nn.Sequential(
        nn.Conv2d(in_ch, out_ch, kernel, padding=pad, dilation=dilation, bias=False),
        nn.BatchNorm2d(out_ch),
        nn.ReLU(inplace=True),
    )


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
    """

    def __init__(self, in_ch: int, out_ch: int, rates: Sequence[int] = (12, 24, 36), dropout: float = 0.0) -> None:
        super().__init__()
        branches: list[nn.Module] = [_conv_bn_relu(in_ch, out_ch, 1)]
        branches += [_conv_bn_relu(in_ch, out_ch, 3, int(rate)) for rate in rates]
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

    def __init__(self, in_ch: int, out_ch: int, rates: Sequence[int] = (12, 24, 36), dropout: float = 0.0) -> None:
        super().__init__(ASPP(in_ch, out_ch, rates, dropout), *_conv_bn_relu(out_ch, out_ch, 3))
