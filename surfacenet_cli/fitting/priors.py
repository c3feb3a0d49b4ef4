"""The fit's objective, term by term: pure functions of tensors (each testable on its own).

``total = photo_loss + Σ_m w_start[m] · start_prior_m + Σ_m w_smooth[m] · smoothness_m
+ w_exposure · exposure_prior (+ paper_loss)``, weights in :mod:`.settings`.

Photo loss
    Charbonnier (``sqrt(e² + ε²) − ε``, ε = :data:`CHARBONNIER_EPS`) of the difference of the
    sRGB-encoded prediction, clipped to [0, 1] as a sensor clips, and the sRGB-encoded photo,
    averaged over valid pixels and channels. sRGB weighs dark and bright pixels as an 8-bit photo
    (and a viewer) does; the robust penalty keeps glints and dust from pulling the maps.

Start prior
    Mean squared difference of each map from the start in the metric encoding (normals as
    ``(n + 1) / 2``, the others linear; :mod:`surfacenet_cli.training.metrics`), so its weight reads
    as "how many squared RMSE units a unit of photo loss is worth".

Smoothness of the correction
    Charbonnier total variation of a map's *correction* (its unconstrained offset from the start),
    in units of the patch: ``mean |∇ offset| · (side / 2)``, so a smooth correction costs the same
    at every level of the pyramid while the start's own texture costs nothing.

Exposure prior
    Mean squared log-exposure: phones that lock exposure give 0; a free phone drifts a little.
"""

from __future__ import annotations

import torch

from ..conventions import CHANNEL_SLICES
from ..rendering.photo import linear_to_srgb

__all__ = [
    "CHARBONNIER_EPS",
    "charbonnier",
    "photo_loss",
    "per_photo_rmse",
    "start_prior",
    "smoothness",
    "exposure_prior",
]

CHARBONNIER_EPS = 1e-3


def charbonnier(x: torch.Tensor, eps: float = CHARBONNIER_EPS) -> torch.Tensor:
    """``sqrt(x² + ε²) − ε`` elementwise: ~|x| for large errors, smooth at 0 (value and gradient 0)."""
    return torch.sqrt(x * x + eps * eps) - eps


def _srgb(x: torch.Tensor) -> torch.Tensor:
    return linear_to_srgb(x.clamp(0.0, 1.0))


def photo_loss(predicted: torch.Tensor, photo_srgb: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sum of the robust sRGB error over valid pixels, and the count of valid pixel-channels.

    Shape:
        predicted: ``(K, 3, H, W)`` linear photo values (gain times radiance).
        photo_srgb: ``(K, 3, H, W)`` the photos, sRGB-encoded.
        valid: ``(K, 1, H, W)`` 0/1.
        returns: two scalars ``(sum, count)``; the loss is ``sum / count`` (split so chunks add up).
    """
    err = charbonnier(_srgb(predicted) - photo_srgb) * valid
    return err.sum(), valid.sum() * 3


def per_photo_rmse(predicted: torch.Tensor, photo_srgb: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``(K,)`` RMSE per photo between the clipped sRGB prediction and the photo over its valid pixels."""
    sq = ((_srgb(predicted) - photo_srgb) ** 2 * valid).sum((1, 2, 3))
    return torch.sqrt(sq / (valid.sum((1, 2, 3)) * 3).clamp_min(1.0))


def _metric(maps: torch.Tensor, name: str) -> torch.Tensor:
    x = maps[:, CHANNEL_SLICES[name]]
    return (x + 1.0) * 0.5 if name == "normal" else x


def start_prior(maps: torch.Tensor, start: torch.Tensor, name: str) -> torch.Tensor:
    """Mean squared difference of map ``name`` from the start, metric encoding; ``(1, 10, H, W)`` each."""
    return ((_metric(maps, name) - _metric(start, name)) ** 2).mean()


def smoothness(offset: torch.Tensor) -> torch.Tensor:
    """Charbonnier total variation of ``(1, C, h, w)`` in patch units (``mean |∇| · side / 2``); 0 for 1-px grids."""
    h, w = offset.shape[-2:]
    scale = max(h, w) / 2.0
    total = offset.new_zeros(())
    if h > 1:
        total = total + charbonnier((offset[..., 1:, :] - offset[..., :-1, :]) * scale).mean()
    if w > 1:
        total = total + charbonnier((offset[..., :, 1:] - offset[..., :, :-1]) * scale).mean()
    return total


def exposure_prior(log_exposure: torch.Tensor) -> torch.Tensor:
    """Mean squared log-exposure of ``(K,)``."""
    return (log_exposure * log_exposure).mean()
