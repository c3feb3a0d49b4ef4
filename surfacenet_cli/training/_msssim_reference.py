"""Reference MS-SSIM per channel: plain autograd over pytorch-msssim's SSIM kernel.

This is the implementation :func:`surfacenet_cli.training.losses.ms_ssim_per_channel` replaced
(it cost as much as a whole generator step on CPU). It is kept, unchanged, as the independent
reference the tests and ``benchmarks/bench_losses.py`` compare the fast one against: same
crop-size rule (:func:`~surfacenet_cli.training.losses._scales`), same window, constants and
scale product, gradients by autograd through pytorch-msssim's grouped convolutions.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from pytorch_msssim.ssim import _fspecial_gauss_1d, _ssim

from .losses import _SIGMA, MS_SSIM_WEIGHTS, _scales

__all__ = ["reference_ms_ssim_per_channel"]


def reference_ms_ssim_per_channel(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """MS-SSIM of every channel, ``(B, C, H, W)`` twice in [0, 1] -> ``(B, C)`` (see module doc)."""
    levels, window = _scales(min(x.shape[-2:]))
    weights = torch.tensor(MS_SSIM_WEIGHTS[:levels], dtype=x.dtype, device=x.device)
    if levels < len(MS_SSIM_WEIGHTS):
        weights = weights / weights.sum()
    win = _fspecial_gauss_1d(window, _SIGMA).repeat(x.shape[1], 1, 1, 1)
    terms = []
    for level in range(levels):
        sim, cs = _ssim(x, y, data_range=1.0, win=win, size_average=False, K=(0.01, 0.03))
        if level < levels - 1:
            terms.append(torch.relu(cs))
            padding = [s % 2 for s in x.shape[2:]]
            x = F.avg_pool2d(x, kernel_size=2, padding=padding)
            y = F.avg_pool2d(y, kernel_size=2, padding=padding)
    terms.append(torch.relu(sim))
    return torch.prod(torch.stack(terms) ** weights.view(-1, 1, 1), dim=0)
