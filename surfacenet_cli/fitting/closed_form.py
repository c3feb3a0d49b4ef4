"""The diffuse albedo in closed form: for fixed normals, roughness and specular the photos are linear in it.

Per pixel and channel, with ``g_k`` the photos' gains::

    photo_k = g_k (ρd A_k + S_k)      A_k = (1 − F0) lit_k / π,  S_k = the specular term
    ρd = clip(Σ_k g_k A_k (y_k − g_k S_k) / Σ_k g_k² A_k², 0, 1)     (valid pixels only)

``A_k`` and ``S_k`` come from two renders (ρd = 1 and ρd = 0). A pixel no photo sees validly keeps
the given diffuse. Least squares in linear light: for one photo it re-renders the photo exactly
wherever ``ρd`` stays in [0, 1].
"""

from __future__ import annotations

import torch

from ..conventions import CHANNEL_SLICES
from ..rendering.point_light import render_point_light
from ..rendering.render import surface_points
from .observations import Observations

__all__ = ["lambert_and_specular", "solve_diffuse"]


def lambert_and_specular(maps: torch.Tensor, cameras: torch.Tensor, lights: torch.Tensor,
                         points: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(A, S)``, each ``(K, 3, H, W)``: the radiance per unit diffuse albedo and the specular radiance."""
    zero = maps.clone()
    zero[:, CHANNEL_SLICES["diffuse"]] = 0.0
    one = maps.clone()
    one[:, CHANNEL_SLICES["diffuse"]] = 1.0
    spec = render_point_light(zero, cameras, lights, points)
    return render_point_light(one, cameras, lights, points) - spec, spec


def solve_diffuse(maps: torch.Tensor, obs: Observations, gains: torch.Tensor, *, budget: int = 1 << 21) -> torch.Tensor:
    """``(1, 3, H, W)`` the least-squares diffuse of ``maps`` (``(1, 10, H, W)``) under ``obs`` with ``gains`` ``(K,)``,
    in row bands of at most ``budget`` photo pixels."""
    h, w = maps.shape[-2:]
    pts = surface_points(h, w)[:2]
    out = maps[:, CHANNEL_SLICES["diffuse"]].clone()
    rows = max(1, budget // max(1, w * obs.count))
    g = gains.view(-1, 1, 1, 1)
    with torch.no_grad():
        for r0 in range(0, h, rows):
            r1 = min(h, r0 + rows)
            lam, spec = lambert_and_specular(maps[:, :, r0:r1], obs.cameras, obs.lights, pts[:, r0:r1])
            y, valid = obs.photos[:, :, r0:r1], obs.valid[:, :, r0:r1]
            num = (g * lam * (y - g * spec) * valid).sum(0, keepdim=True)
            den = (g * g * lam * lam * valid).sum(0, keepdim=True)
            out[:, :, r0:r1] = torch.where(den > 0, num / den.clamp_min(1e-20), out[:, :, r0:r1]).clamp(0.0, 1.0)
    return out
