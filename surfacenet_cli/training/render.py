"""Differentiable SVBRDF renderer (torch): Cook-Torrance GGX over a flat patch.

BRDF (per pixel, per light; ``n`` normal, ``l`` to the light, ``v`` to the camera, ``h = (l+v)/|l+v|``)::

    f = ρd · (1 − F0) / π  +  D · F · Vis / 4
    D   = α² / (π ((n·h)² (α² − 1) + 1)²)           GGX, Walter et al. 2007; α = roughness²
    F   = F0 + (1 − F0) (1 − v·h)⁵                  Schlick
    Vis = 1 / ((n·l (1 − k) + k) (n·v (1 − k) + k)) Smith/Schlick-GGX, k = α / 2,
                                                     i.e. G1(n·l) G1(n·v) / (n·l n·v)

which is the Substance-style model of Deschaintre et al. (diffuse scaled by ``1 − F0``). Radiance
is ``Σ_lights f · E · max(n·l, 0)`` with ``E = I / d² · cone`` for point lights and the given
irradiance for directional ones (see :mod:`surfacenet_cli.training.scenes` for the geometry and
units: a white Lambertian at normal incidence under unit irradiance has radiance ``1/π``).

Maps come in the conventions of :mod:`surfacenet_cli.conventions` (``(B, 10, H, W)``, linear,
unit normals +Y up). Computation is float32 whatever the autocast state (float64 maps stay float64,
for references and gradcheck); the output is linear radiance ``(B, 3, H, W)`` on the maps' device.

The scene and photo helpers are re-exported here: this module is the renderer's public face.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ..conventions import CHANNEL_SLICES, TOTAL_CHANNELS, roughness_to_alpha
from .photo import (
    MAX_HIGHLIGHT_DARKENING,
    PhotoParams,
    highlight_gain,
    jpeg_compress,
    linear_to_srgb,
    sample_photo_params,
    srgb_to_linear,
    to_photo,
)
from .scenes import (
    DEFAULT_FLASH_INTENSITY,
    DEFAULT_FLASH_SPREAD,
    DEFAULT_FOV_DEG,
    SCENES,
    FlashSpread,
    Scene,
    TilePlacement,
    TileScenes,
    camera_distance,
    concat_scenes,
    flash_scene,
    make_scene,
    natural_scene,
    paper_eval_scenes,
    place_scene,
    sample_scenes,
    sample_tile_scenes,
)

__all__ = [
    "ALPHA_MIN",
    "render",
    "Renderer",
    "surface_points",
    # re-exported
    "Scene",
    "FlashSpread",
    "TilePlacement",
    "TileScenes",
    "place_scene",
    "sample_tile_scenes",
    "DEFAULT_FLASH_SPREAD",
    "DEFAULT_FOV_DEG",
    "DEFAULT_FLASH_INTENSITY",
    "SCENES",
    "make_scene",
    "camera_distance",
    "concat_scenes",
    "flash_scene",
    "natural_scene",
    "paper_eval_scenes",
    "sample_scenes",
    "to_photo",
    "MAX_HIGHLIGHT_DARKENING",
    "highlight_gain",
    "PhotoParams",
    "sample_photo_params",
    "jpeg_compress",
    "linear_to_srgb",
    "srgb_to_linear",
]

#: Smallest GGX alpha (roughness ≈ 0.03): keeps D finite for mirror-like pixels.
ALPHA_MIN: float = 1e-3
#: Lights shaded together; bounds the memory of one step to about ``chunk · B · 3 · H · W`` floats.
_LIGHT_CHUNK = 8


def surface_points(height: int, width: int, *, device: torch.device | str | None = None,
                   dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Patch positions of the pixel centres, ``(3, H, W)``: x right, y up (row 0 at the top), z = 0.

    Pixels are square with pitch ``2 / max(H, W)``, centred on the origin, so a square image spans
    exactly ``[-1, 1]²``.
    """
    pitch = 2.0 / max(height, width)
    x = (torch.arange(width, device=device, dtype=dtype) - (width - 1) / 2) * pitch
    y = -(torch.arange(height, device=device, dtype=dtype) - (height - 1) / 2) * pitch
    yy, xx = torch.meshgrid(y, x, indexing="ij")
    return torch.stack([xx, yy, torch.zeros_like(xx)], 0)


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(dim=2, keepdim=True)


def _shade(normal: torch.Tensor, diffuse: torch.Tensor, specular: torch.Tensor, alpha: torch.Tensor,
           wo: torch.Tensor, wi: torch.Tensor, irradiance: torch.Tensor) -> torch.Tensor:
    """Reflected radiance summed over a chunk of lights.

    Shapes: material terms ``(B, 1, C, H, W)``; ``wi`` ``(B, L, 3, H|1, W|1)``; ``irradiance``
    ``(B, L, 3, H|1, W|1)``. Returns ``(B, 3, H, W)``.
    """
    h = F.normalize(wi + wo, dim=2, eps=1e-12)
    n_l = _dot(normal, wi)
    n_v = _dot(normal, wo).clamp_min(0.0)
    n_h = _dot(normal, h)
    v_h = _dot(wo, h).clamp(0.0, 1.0)
    a2 = alpha * alpha
    denom = (n_h * n_h) * (a2 - 1.0) + 1.0
    d = torch.where(n_h > 0, a2 / (math.pi * denom * denom), torch.zeros_like(n_h))
    fresnel = specular + (1.0 - specular) * (1.0 - v_h) ** 5
    k = alpha / 2
    n_l_pos = n_l.clamp_min(0.0)
    vis = 1.0 / ((n_l_pos * (1 - k) + k) * (n_v * (1 - k) + k))
    brdf = diffuse * (1.0 - specular) / math.pi + d * fresnel * vis / 4.0
    return (brdf * irradiance * n_l_pos).sum(dim=1)


def _check(svbrdf: torch.Tensor, scene: Scene) -> None:
    if svbrdf.dim() != 4 or svbrdf.shape[1] != TOTAL_CHANNELS:
        raise ValueError(f"svbrdf must be (B, {TOTAL_CHANNELS}, H, W), got {tuple(svbrdf.shape)}")
    if scene.batch_size != svbrdf.shape[0]:
        raise ValueError(
            f"scene batch {scene.batch_size} does not match svbrdf batch {svbrdf.shape[0]} "
            "(use scene.repeat / svbrdf.repeat_interleave to pair them)"
        )


def _active(mask: torch.Tensor) -> torch.Tensor:
    """Indices of light slots used by some batch item (unused padding is skipped)."""
    return torch.nonzero(mask.any(dim=0), as_tuple=False).squeeze(1)


def render(svbrdf: torch.Tensor, scene: Scene) -> torch.Tensor:
    """Render materials under scenes.

    Shape:
        svbrdf: ``(B, 10, H, W)`` maps in the conventional order and encoding (any float dtype;
        normals are renormalised, other maps clamped to [0, 1]).
        scene: a :class:`Scene` of batch ``B`` (on any device; moved to the maps' device).
        returns: ``(B, 3, H, W)`` linear radiance, float32 (float64 for float64 maps).
    """
    _check(svbrdf, scene)
    with torch.autocast(svbrdf.device.type, enabled=False):
        # Half precisions are promoted to float32; float64 stays (gradcheck, references).
        work = torch.float64 if svbrdf.dtype == torch.float64 else torch.float32
        x = svbrdf.to(work)
        dev = x.device
        scene = scene.to(device=dev, dtype=work)
        b, _, hgt, wid = x.shape
        diffuse = x[:, CHANNEL_SLICES["diffuse"]].clamp(0.0, 1.0).unsqueeze(1)
        normal = F.normalize(x[:, CHANNEL_SLICES["normal"]], dim=1, eps=1e-12).unsqueeze(1)
        rough = x[:, CHANNEL_SLICES["roughness"]].clamp(0.0, 1.0)
        alpha = roughness_to_alpha(rough).clamp_min(ALPHA_MIN).unsqueeze(1)
        specular = x[:, CHANNEL_SLICES["specular"]].clamp(0.0, 1.0).unsqueeze(1)
        pts = surface_points(hgt, wid, device=dev, dtype=work)[None, None]  # (1, 1, 3, H, W)
        wo = F.normalize(scene.camera[:, None, :, None, None] - pts, dim=2, eps=1e-12)

        out = torch.zeros(b, 3, hgt, wid, device=dev, dtype=work)
        points = _active(scene.light_intensity.detach().abs().sum(-1) > 0)
        for start in range(0, points.numel(), _LIGHT_CHUNK):
            idx = points[start:start + _LIGHT_CHUNK]
            pos = scene.light_pos[:, idx, :, None, None]
            to_light = pos - pts
            dist2 = _dot(to_light, to_light).clamp_min(1e-12)
            wi = to_light * torch.rsqrt(dist2)
            irr = scene.light_intensity[:, idx, :, None, None] / dist2
            axis = F.normalize(scene.light_axis[:, idx], dim=-1)[..., None, None]
            cos_axis = (-_dot(wi, axis)).clamp_min(1e-12)
            # exp(e·log c) rather than c**e: e = 0 gives 1 with a finite gradient.
            cone = torch.exp(scene.light_exponent[:, idx, None, None, None] * torch.log(cos_axis))
            out = out + _shade(normal, diffuse, specular, alpha, wo, wi, irr * cone)
        dirs = _active(scene.dir_irradiance.detach().abs().sum(-1) > 0)
        for start in range(0, dirs.numel(), _LIGHT_CHUNK):
            idx = dirs[start:start + _LIGHT_CHUNK]
            wi = F.normalize(scene.dir_direction[:, idx], dim=-1)[..., None, None]
            irr = scene.dir_irradiance[:, idx, :, None, None]
            out = out + _shade(normal, diffuse, specular, alpha, wo, wi, irr)
        return out


class Renderer(nn.Module):
    """``nn.Module`` wrapper of :func:`render` (no parameters)."""

    def forward(self, svbrdf: torch.Tensor, scene: Scene) -> torch.Tensor:  # noqa: D102
        return render(svbrdf, scene)
