"""The renderer's one-point-light case with hand-written gradients: what the fitting core iterates on.

``render_point_light(svbrdf, cameras, lights)`` equals :func:`.render.render` under one isotropic
point light of unit intensity per batch item (the BRDF and geometry of :mod:`.render`, tested
against it in float64), but its backward pass is written out instead of recorded by autograd: a
fit re-renders every photo hundreds of times, and autograd's tape of the ~60 operations of the
general renderer was most of the fit's time and memory.

Shapes:
    svbrdf: ``(1, 10, H, W)`` (one material seen by every photo) or ``(B, 10, H, W)``.
    cameras, lights: ``(B, 3)``, patch units (:mod:`.scenes`).
    points: ``(2, H, W)`` plane positions of the pixels, or ``None`` for the patch itself.
    returns: ``(B, 3, H, W)`` linear radiance; gradients flow to ``svbrdf`` (not to the geometry).

Per pixel, with ``n`` the unit normal, ``l``, ``v`` the unit directions to the light and the camera,
``E = 1 / d²`` the light's irradiance factor, ``α = max(r², ALPHA_MIN)``::

    n·h = (n·l + n·v) / |l + v|     v·h = (1 + v·l) / |l + v|   (geometry only)
    D   = α² / (π ((n·h)² (α² − 1) + 1)²)   (0 where n·h ≤ 0)
    Vis = 1 / ((max(n·l, 0)(1 − k) + k) (max(n·v, 0)(1 − k) + k)),  k = α / 2
    lit = max(n·l, 0) E,   spec = D Vis lit / 4,   f = (1 − v·h)⁵
    out = ρd (1 − F0) lit / π + spec (F0 (1 − f) + f)
"""

from __future__ import annotations

import math

import torch

from ..conventions import CHANNEL_SLICES, TOTAL_CHANNELS
from .render import ALPHA_MIN, surface_points

__all__ = ["render_point_light"]


def _geometry(cameras: torch.Tensor, lights: torch.Tensor, pts: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Unit ``l``, ``v`` ``(B, 3, H, W)``, ``E`` and the constants ``1/|l+v|``, ``f`` ``(B, 1, H, W)``."""
    p = pts[None]  # (1, 3, H, W)
    to_light = lights[:, :, None, None] - p
    dist2 = (to_light * to_light).sum(1, keepdim=True).clamp_min(1e-12)
    l_dir = to_light * torch.rsqrt(dist2)
    to_cam = cameras[:, :, None, None] - p
    v_dir = to_cam * torch.rsqrt((to_cam * to_cam).sum(1, keepdim=True).clamp_min(1e-24))
    vl = (v_dir * l_dir).sum(1, keepdim=True)
    inv_len = torch.rsqrt((2.0 + 2.0 * vl).clamp_min(1e-24))
    vh = ((vl + 1.0) * inv_len).clamp(0.0, 1.0)
    fresnel = (1.0 - vh) ** 5
    return l_dir, v_dir, 1.0 / dist2, inv_len, fresnel


class _PointShade(torch.autograd.Function):
    """Shading of unit normals, albedos and alpha under precomputed geometry (see the module docstring)."""

    @staticmethod
    def forward(ctx, diffuse, normal, alpha, specular, l_dir, v_dir, irr, inv_len, fresnel):  # noqa: D102
        nl = (normal * l_dir).sum(1, keepdim=True)
        nv = (normal * v_dir).sum(1, keepdim=True)
        nl_pos = nl.clamp_min(0.0)
        nv_pos = nv.clamp_min(0.0)
        nh = (nl + nv) * inv_len
        a2 = alpha * alpha
        den = nh * nh * (a2 - 1.0) + 1.0
        d_term = torch.where(nh > 0, a2 / (math.pi * den * den), torch.zeros_like(nh))
        k = alpha * 0.5
        p_l = nl_pos * (1.0 - k) + k
        p_v = nv_pos * (1.0 - k) + k
        vis = 1.0 / (p_l * p_v)
        lit = nl_pos * irr
        spec = d_term * vis * lit * 0.25
        lobe = specular * (1.0 - fresnel) + fresnel
        out = diffuse * (1.0 - specular) * (lit / math.pi) + spec * lobe
        ctx.save_for_backward(diffuse, specular, alpha, l_dir, v_dir, irr, inv_len, fresnel, nl, nv, nh, den,
                              d_term, vis, lit, spec, p_l, p_v)
        ctx.shapes = (diffuse.shape, normal.shape, alpha.shape, specular.shape)
        return out

    @staticmethod
    def backward(ctx, grad):  # noqa: D102
        (diffuse, specular, alpha, l_dir, v_dir, irr, inv_len, fresnel, nl, nv, nh, den, d_term, vis, lit, spec,
         p_l, p_v) = ctx.saved_tensors
        d_shape, n_shape, a_shape, s_shape = ctx.shapes
        lit_pi = lit / math.pi
        g_diffuse = grad * (1.0 - specular) * lit_pi
        g_specular = grad * (spec * (1.0 - fresnel) - diffuse * lit_pi)
        g_diff_lit = (grad * diffuse * (1.0 - specular)).sum(1, keepdim=True) / math.pi
        g_spec = (grad * (specular * (1.0 - fresnel) + fresnel)).sum(1, keepdim=True)
        k = alpha * 0.5
        a2 = alpha * alpha
        g_lit = g_diff_lit + g_spec * d_term * vis * 0.25
        g_d = g_spec * vis * lit * 0.25
        g_vis = g_spec * d_term * lit * 0.25
        pos = nh > 0
        inv_den3 = 1.0 / (math.pi * den * den * den)
        dd_dnh = torch.where(pos, -4.0 * a2 * nh * (a2 - 1.0) * inv_den3, torch.zeros_like(nh))
        dd_da2 = torch.where(pos, (den - 2.0 * a2 * nh * nh) * inv_den3, torch.zeros_like(nh))
        g_nh = g_d * dd_dnh * inv_len
        l_on = (nl > 0).to(nl.dtype)
        v_on = (nv > 0).to(nv.dtype)
        g_nl = g_lit * irr * l_on - g_vis * vis / p_l * (1.0 - k) * l_on + g_nh
        g_nv = -g_vis * vis / p_v * (1.0 - k) * v_on + g_nh
        nl_pos, nv_pos = nl.clamp_min(0.0), nv.clamp_min(0.0)
        dvis_dk = -vis * ((1.0 - nl_pos) / p_l + (1.0 - nv_pos) / p_v)
        g_alpha = g_d * dd_da2 * 2.0 * alpha + g_vis * dvis_dk * 0.5
        g_normal = g_nl * l_dir + g_nv * v_dir

        def reduce(g: torch.Tensor, shape: torch.Size) -> torch.Tensor:
            return g.sum(0, keepdim=True) if shape[0] == 1 and g.shape[0] != 1 else g

        return (reduce(g_diffuse, d_shape), reduce(g_normal, n_shape), reduce(g_alpha, a_shape),
                reduce(g_specular, s_shape), None, None, None, None, None)


def render_point_light(svbrdf: torch.Tensor, cameras: torch.Tensor, lights: torch.Tensor,
                       points: torch.Tensor | None = None) -> torch.Tensor:
    """Radiance under one unit-intensity isotropic point light per item (see the module docstring)."""
    if svbrdf.dim() != 4 or svbrdf.shape[1] != TOTAL_CHANNELS:
        raise ValueError(f"svbrdf must be (B, {TOTAL_CHANNELS}, H, W), got {tuple(svbrdf.shape)}")
    b = cameras.shape[0]
    if cameras.shape != (b, 3) or lights.shape != (b, 3) or svbrdf.shape[0] not in (1, b):
        raise ValueError(f"cameras and lights must be (B, 3) with the svbrdf's batch 1 or B; got {tuple(cameras.shape)}, "
                         f"{tuple(lights.shape)} for svbrdf {tuple(svbrdf.shape)}")
    with torch.autocast(svbrdf.device.type, enabled=False):
        work = torch.float64 if svbrdf.dtype == torch.float64 else torch.float32
        x = svbrdf.to(work)
        h, w = x.shape[-2:]
        if points is None:
            pts = surface_points(h, w, device=x.device, dtype=work)
        else:
            if points.shape != (2, h, w):
                raise ValueError(f"points must be (2, {h}, {w}), got {tuple(points.shape)}")
            xy = points.to(device=x.device, dtype=work)
            pts = torch.cat([xy, torch.zeros_like(xy[:1])], 0)
        geometry = _geometry(cameras.to(x.device, work), lights.to(x.device, work), pts)
        diffuse = x[:, CHANNEL_SLICES["diffuse"]].clamp(0.0, 1.0)
        n = x[:, CHANNEL_SLICES["normal"]]
        normal = n * torch.rsqrt((n * n).sum(1, keepdim=True).clamp_min(1e-24))
        rough = x[:, CHANNEL_SLICES["roughness"]].clamp(0.0, 1.0)
        alpha = (rough * rough).clamp_min(ALPHA_MIN)
        specular = x[:, CHANNEL_SLICES["specular"]].clamp(0.0, 1.0)
        return _PointShade.apply(diffuse, normal, alpha, specular, *geometry)
