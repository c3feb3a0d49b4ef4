"""The fit's unknowns: the maps as unconstrained offsets from the start, each map at its own resolution.

Encoding (:func:`encode` / :func:`decode`), 9 unconstrained channels for the 10 map channels:

=========  ========  ==========================================================
map        channels  unconstrained form
=========  ========  ==========================================================
diffuse    3         ``logit(d)``, ``d`` clamped to ``[DIFFUSE_MIN, 1 - DIFFUSE_MIN]`` first
normal     2         slopes ``(x, y) / z`` (``z`` floored at ``MIN_Z``); decoded ``(sx, sy, 1) / |.|``
roughness  1         ``logit(r)``, ``r`` clamped to ``ROUGHNESS_RANGE``
specular   3         ``logit(F0)``, clamped to ``SPECULAR_RANGE``
=========  ========  ==========================================================

So every value of the offsets decodes to valid maps (unit normals facing up, albedos in (0, 1))
and gradients never vanish at a clamp.

The maps at a level of the fit are ``decode(encode(start_at_that_level) + Up(offset_m))``: the start
keeps its own detail at every level, and each map's *correction* lives on a grid no finer than
that map's resolution cap (``Up``: bilinear to the level's size). A map with cap 0 is not fitted
(its offset is absent: it stays the start's).

The normals' correction is a *height* field (in pixels of its grid) by default, whose slopes
(:func:`height_slopes`) are added to the start's: a real surface's relief is integrable, and a
highlight that the fit would otherwise explain by tilting pixels one by one cannot be faked by a
height without a bump around it.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import nn

from ..conventions import CHANNEL_SLICES, MAP_NAMES

__all__ = [
    "DIFFUSE_MIN",
    "MIN_Z",
    "ROUGHNESS_RANGE",
    "SPECULAR_RANGE",
    "PARAM_SLICES",
    "PARAM_CHANNELS",
    "encode",
    "decode",
    "upsample",
    "height_slopes",
    "OffsetField",
]

DIFFUSE_MIN = 1e-3
#: Normals are at most ~84° from the surface normal (slopes up to 10).
MIN_Z = 0.1
ROUGHNESS_RANGE = (0.02, 0.995)
SPECULAR_RANGE = (1e-3, 0.995)

#: Channel slices of each map in the 9-channel unconstrained form.
PARAM_SLICES: dict[str, slice] = {"diffuse": slice(0, 3), "normal": slice(3, 5), "roughness": slice(5, 6),
                                  "specular": slice(6, 9)}
PARAM_CHANNELS = 9


def _logit(x: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    x = x.clamp(lo, hi)
    return torch.log(x) - torch.log1p(-x)


def encode(maps: torch.Tensor) -> torch.Tensor:
    """``(B, 10, H, W)`` maps (conventions) -> ``(B, 9, H, W)`` unconstrained values."""
    n = maps[:, CHANNEL_SLICES["normal"]]
    z = n[:, 2:3].clamp_min(MIN_Z)
    return torch.cat([
        _logit(maps[:, CHANNEL_SLICES["diffuse"]], DIFFUSE_MIN, 1 - DIFFUSE_MIN),
        n[:, :2] / z,
        _logit(maps[:, CHANNEL_SLICES["roughness"]], *ROUGHNESS_RANGE),
        _logit(maps[:, CHANNEL_SLICES["specular"]], *SPECULAR_RANGE),
    ], 1)


def decode(values: torch.Tensor) -> torch.Tensor:
    """``(B, 9, H, W)`` unconstrained values -> ``(B, 10, H, W)`` maps (unit normals, albedos in (0, 1))."""
    slopes = values[:, PARAM_SLICES["normal"]]
    inv = torch.rsqrt(1.0 + (slopes * slopes).sum(1, keepdim=True))
    return torch.cat([
        torch.sigmoid(values[:, PARAM_SLICES["diffuse"]]),
        slopes * inv,
        inv,
        torch.sigmoid(values[:, PARAM_SLICES["roughness"]]),
        torch.sigmoid(values[:, PARAM_SLICES["specular"]]),
    ], 1)


def upsample(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize of ``(B, C, h, w)`` to ``size`` (pixel centres aligned; identity at equal size)."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


def _cap_size(size: tuple[int, int], cap: int) -> tuple[int, int]:
    """The grid of a correction capped at ``cap`` pixels on the long side (never finer than ``size``)."""
    h, w = size
    long = max(h, w)
    if cap >= long:
        return h, w
    return max(1, round(h * cap / long)), max(1, round(w * cap / long))


def height_slopes(height: torch.Tensor) -> torch.Tensor:
    """``(1, 1, h, w)`` height in units of its grid's pixel -> ``(1, 2, h, w)`` slopes ``(−∂z/∂x, −∂z/∂y)``
    (y up), the normal's ``(x, y) / z``; central differences inside, one-sided at the borders
    (``torch.gradient``). In pixel units a step of the optimiser tilts the normals alike at every level."""
    h, w = height.shape[-2:]
    if h < 2 or w < 2:
        return torch.zeros(1, 2, h, w, dtype=height.dtype)
    d_row, d_col = torch.gradient(height[0, 0])
    # rows grow downwards, y up: dz/dy = -dz/drow, so the normal's y/z = -dz/dy = +dz/drow.
    return torch.stack([-d_col, d_row])[None]


class OffsetField(nn.Module):
    """Per-map corrections in the unconstrained form, each on its own grid.

    Args:
        size: the level's map size ``(H, W)``.
        caps: map name -> largest long side of its correction grid (0: not fitted). Maps absent
            from ``caps`` are not fitted.
        previous: the field of the coarser level, whose corrections are upsampled as the start.
    """

    def __init__(self, size: tuple[int, int], caps: Mapping[str, int], previous: OffsetField | None = None,
                 *, normal_as_height: bool = True) -> None:
        super().__init__()
        self.size = (int(size[0]), int(size[1]))
        self.normal_as_height = normal_as_height
        self.offsets = nn.ParameterDict()
        for name in MAP_NAMES:
            cap = int(caps.get(name, 0))
            if cap <= 0:
                continue
            grid = _cap_size(self.size, cap)
            channels = PARAM_SLICES[name].stop - PARAM_SLICES[name].start
            if name == "normal" and normal_as_height:
                channels = 1
            if previous is not None and name in previous.offsets:
                init = upsample(previous.offsets[name].detach(), grid).clone()
                if name == "normal" and normal_as_height:
                    # heights are in pixels of their grid: a finer grid's pixel is smaller
                    init = init * (max(grid) / max(previous.offsets[name].shape[-2:]))
            else:
                init = torch.zeros(1, channels, *grid)
            self.offsets[name] = nn.Parameter(init)

    def correction(self) -> torch.Tensor:
        """``(1, 9, H, W)`` the corrections at the level's size (zeros where a map is not fitted)."""
        parts = []
        for name in MAP_NAMES:
            sl = PARAM_SLICES[name]
            if name == "normal" and name in self.offsets and self.normal_as_height:
                parts.append(upsample(height_slopes(self.offsets[name]), self.size))
            elif name in self.offsets:
                parts.append(upsample(self.offsets[name], self.size))
            else:
                parts.append(torch.zeros(1, sl.stop - sl.start, *self.size))
        return torch.cat(parts, 1)

    def maps(self, start_encoded: torch.Tensor) -> torch.Tensor:
        """``(1, 10, H, W)`` maps: ``decode(start_encoded + correction)``."""
        return decode(start_encoded + self.correction())
