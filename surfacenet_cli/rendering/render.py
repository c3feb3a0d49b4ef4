"""Differentiable SVBRDF renderer (torch): Cook-Torrance GGX over a flat patch.

BRDF (per pixel, per light; ``n`` normal, ``l`` to the light, ``v`` to the camera, ``h = (l+v)/|l+v|``)::

    f = ρd · (1 − F0) / π  +  D · F · Vis / 4
    D   = α² / (π ((n·h)² (α² − 1) + 1)²)           GGX, Walter et al. 2007; α = roughness²
    F   = F0 + (1 − F0) (1 − v·h)⁵                  Schlick
    Vis = 1 / ((n·l (1 − k) + k) (n·v (1 − k) + k)) Smith/Schlick-GGX, k = α / 2,
                                                     i.e. G1(n·l) G1(n·v) / (n·l n·v)

which is the Substance-style model of Deschaintre et al. (diffuse scaled by ``1 − F0``). Radiance
is ``Σ_lights f · E · max(n·l, 0)`` with ``E = I / d² · cone`` for point lights and the given
irradiance for directional ones (see :mod:`surfacenet_cli.rendering.scenes` for the geometry and
units: a white Lambertian at normal incidence under unit irradiance has radiance ``1/π``).

Maps come in the conventions of :mod:`surfacenet_cli.conventions` (``(B, 10, H, W)``, linear,
unit normals +Y up). Computation is float32 whatever the autocast state (float64 maps stay float64,
for references and gradcheck); the output is linear radiance ``(B, 3, H, W)`` on the maps' device.

The scene and photo helpers are re-exported here: this module is the renderer's public face.
"""

from __future__ import annotations

import math

import torch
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


def _dot1(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-pixel dot product of ``(B, 3, H, W)`` fields -> ``(B, 1, H, W)``."""
    return (a * b).sum(dim=1, keepdim=True)


def _unit(x: torch.Tensor, dim: int) -> torch.Tensor:
    """``x / max(|x|, 1e-12)`` along ``dim``, as ``F.normalize(x, dim=dim, eps=1e-12)``.

    Written with ``rsqrt`` of the summed squares because ``F.normalize`` goes through
    ``torch.linalg.vector_norm``, which on this CPU build is ~15x slower for these small channel
    dimensions (29 ms vs 2 ms for a (6, 3, 192, 192) tensor on one thread): it was most of the
    data stream's time.
    """
    return x * torch.rsqrt((x * x).sum(dim=dim, keepdim=True).clamp_min(1e-24))


def _light_sum(colour: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``Σ_l colour[b, l, c] · weight[b, l, y, x]``: ``(B, L, 3)`` and ``(B, L, H, W)`` -> ``(B, 3, H, W)``."""
    b, n, h, w = weight.shape
    return torch.bmm(colour.transpose(1, 2), weight.reshape(b, n, h * w)).reshape(b, 3, h, w)


def _shade(diffuse: torch.Tensor, specular: torch.Tensor, alpha: torch.Tensor, n_v: torch.Tensor,
           n_wo: torch.Tensor, n_l: torch.Tensor, wo_wi: torch.Tensor, colour: torch.Tensor,
           falloff: torch.Tensor | None) -> torch.Tensor:
    """Reflected radiance summed over a chunk of ``L`` lights.

    Every per-light quantity is a scalar field, so nothing three-channel is built per light: the
    half vector enters only through ``n·h = (n·l + n·v) / |l + v|`` and ``v·h = (v·l + 1) / |l + v|``
    with ``|l + v|² = 2 + 2 v·l`` (unit ``l`` and ``v``), and the light colours are applied by one
    matrix product per term (Fresnel's ``F0 + (1 − F0) f`` splits into ``F0 (1 − f) + f``).

    Shapes: ``diffuse``, ``specular`` ``(B, 3, H, W)``; ``alpha``, ``n_v`` (``n·v`` clamped at 0),
    ``n_wo`` (``n·v`` unclamped) ``(B, 1, H, W)``; ``n_l``, ``wo_wi`` (``v·l``) ``(B, L, H, W)``;
    ``colour`` ``(B, L, 3)`` (intensity or irradiance per light); ``falloff`` ``(B, L, H, W)``
    scalar irradiance factor (``1/d²`` and cone) or ``None`` (directional lights). Returns
    ``(B, 3, H, W)``.
    """
    inv_len = torch.rsqrt((2.0 + 2.0 * wo_wi).clamp_min(1e-24))
    n_h = (n_l + n_wo) * inv_len
    v_h = ((wo_wi + 1.0) * inv_len).clamp(0.0, 1.0)
    a2 = alpha * alpha
    denom = (n_h * n_h) * (a2 - 1.0) + 1.0
    d = torch.where(n_h > 0, a2 / (math.pi * denom * denom), torch.zeros_like(n_h))
    schlick = (1.0 - v_h) ** 5
    k = alpha / 2
    n_l_pos = n_l.clamp_min(0.0)
    vis = 1.0 / ((n_l_pos * (1 - k) + k) * (n_v * (1 - k) + k))
    lit = n_l_pos if falloff is None else n_l_pos * falloff
    spec = d * vis * lit / 4.0
    spec_f = spec * schlick
    return (diffuse * (1.0 - specular) / math.pi * _light_sum(colour, lit)
            + specular * _light_sum(colour, spec - spec_f) + _light_sum(colour, spec_f))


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


def _check_points(points: torch.Tensor, svbrdf: torch.Tensor) -> None:
    b, _, h, w = svbrdf.shape
    if not ((points.dim() == 3 and points.shape == (2, h, w))
            or (points.dim() == 4 and points.shape[1:] == (2, h, w) and points.shape[0] in (1, b))):
        raise ValueError(f"points must be (2, {h}, {w}) or (B, 2, {h}, {w}), got {tuple(points.shape)}")


def render(svbrdf: torch.Tensor, scene: Scene, points: torch.Tensor | None = None) -> torch.Tensor:
    """Render materials under scenes.

    Shape:
        svbrdf: ``(B, 10, H, W)`` maps in the conventional order and encoding (any float dtype;
        normals are renormalised, other maps clamped to [0, 1]).
        scene: a :class:`Scene` of batch ``B`` (on any device; moved to the maps' device).
        points: where on the plane ``z = 0`` each pixel is, ``(2, H, W)`` or ``(B, 2, H, W)``
            ``(x, y)`` in patch units; ``None``: the patch itself (:func:`surface_points`). A tile of
            a larger material, the paper around it, or the texels a perspective photo sees.
        returns: ``(B, 3, H, W)`` linear radiance, float32 (float64 for float64 maps).
    """
    _check(svbrdf, scene)
    if points is not None:
        _check_points(points, svbrdf)
    with torch.autocast(svbrdf.device.type, enabled=False):
        # Half precisions are promoted to float32; float64 stays (gradcheck, references).
        work = torch.float64 if svbrdf.dtype == torch.float64 else torch.float32
        x = svbrdf.to(work)
        dev = x.device
        scene = scene.to(device=dev, dtype=work)
        b, _, hgt, wid = x.shape
        diffuse = x[:, CHANNEL_SLICES["diffuse"]].clamp(0.0, 1.0)
        normal = _unit(x[:, CHANNEL_SLICES["normal"]], dim=1)
        rough = x[:, CHANNEL_SLICES["roughness"]].clamp(0.0, 1.0)
        alpha = roughness_to_alpha(rough).clamp_min(ALPHA_MIN)
        specular = x[:, CHANNEL_SLICES["specular"]].clamp(0.0, 1.0)
        if points is None:
            pts = surface_points(hgt, wid, device=dev, dtype=work)[None]  # (1, 3, H, W)
            px, py = pts[0, 0, :1, :], pts[0, 1, :, :1]  # (1, W) columns, (H, 1) rows
        else:
            xy = points.to(device=dev, dtype=work)
            xy = xy[None] if xy.dim() == 3 else xy
            pts = torch.cat([xy, torch.zeros_like(xy[:, :1])], 1)  # (1 or B, 3, H, W)
            px, py = xy[:, 0:1], xy[:, 1:2]  # (1 or B, 1, H, W)
        wo = _unit(scene.camera[:, :, None, None] - pts, dim=1)  # (B, 3, H, W)
        n_wo = _dot1(normal, wo)
        n_v = n_wo.clamp_min(0.0)
        flat_n, flat_wo = normal.reshape(b, 3, -1), wo.reshape(b, 3, -1)
        n_pts = normal[:, :1] * px + normal[:, 1:2] * py  # n·p (p has z = 0)
        wo_pts = wo[:, :1] * px + wo[:, 1:2] * py

        def dots(vectors: torch.Tensor, flat: torch.Tensor) -> torch.Tensor:
            """``(B, L, 3)`` constant vectors · a per-pixel ``(B, 3, H·W)`` field -> ``(B, L, H, W)``."""
            return torch.bmm(vectors, flat).reshape(b, -1, hgt, wid)

        out = torch.zeros(b, 3, hgt, wid, device=dev, dtype=work)
        points = _active(scene.light_intensity.detach().abs().sum(-1) > 0)
        for start in range(0, points.numel(), _LIGHT_CHUNK):
            idx = points[start:start + _LIGHT_CHUNK]
            pos = scene.light_pos[:, idx]  # (B, L, 3)
            lx, ly, lz = (pos[..., i, None, None] for i in range(3))
            dist2 = ((lx - px) ** 2 + (ly - py) ** 2 + lz * lz).clamp_min(1e-12)  # (B, L, H, W)
            inv_d = torch.rsqrt(dist2)
            # l = (pos − p) / d, so n·l = (n·pos − n·p) / d and v·l likewise.
            n_l = (dots(pos, flat_n) - n_pts) * inv_d
            wo_wi = (dots(pos, flat_wo) - wo_pts) * inv_d
            falloff = inv_d * inv_d
            exponent = scene.light_exponent[:, idx, None, None]
            if exponent.requires_grad or bool((exponent != 0).any()):
                axis = _unit(scene.light_axis[:, idx], dim=-1)
                ax, ay, az = (axis[..., i, None, None] for i in range(3))
                cos_axis = (-(ax * (lx - px) + ay * (ly - py) + az * lz) * inv_d).clamp_min(1e-12)
                # exp(e·log c) rather than c**e: e = 0 gives 1 with a finite gradient.
                falloff = falloff * torch.exp(exponent * torch.log(cos_axis))
            out = out + _shade(diffuse, specular, alpha, n_v, n_wo, n_l, wo_wi,
                               scene.light_intensity[:, idx], falloff)
        dirs = _active(scene.dir_irradiance.detach().abs().sum(-1) > 0)
        for start in range(0, dirs.numel(), _LIGHT_CHUNK):
            idx = dirs[start:start + _LIGHT_CHUNK]
            wi = _unit(scene.dir_direction[:, idx], dim=-1)  # (B, L, 3)
            out = out + _shade(diffuse, specular, alpha, n_v, n_wo, dots(wi, flat_n), dots(wi, flat_wo),
                               scene.dir_irradiance[:, idx], None)
        return out


class Renderer(nn.Module):
    """``nn.Module`` wrapper of :func:`render` (no parameters)."""

    def forward(self, svbrdf: torch.Tensor, scene: Scene,
                points: torch.Tensor | None = None) -> torch.Tensor:  # noqa: D102
        return render(svbrdf, scene, points)
