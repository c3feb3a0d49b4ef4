"""Diffuse/specular <-> metal/rough: the one place converting between the two PBR workflows.

The metal/rough model (glTF 2.0, Unreal, Substance) describes a pixel by a base colour ``b``
(linear RGB) and a metalness ``m``; in the diffuse/specular parameterisation of this project
(:mod:`surfacenet_cli.conventions`) that pixel has, per channel and in linear values,

    diffuse  d = b (1 - m)
    specular s = F0_d (1 - m) + b m          with F0_d = :data:`DIELECTRIC_F0` = 0.04

(:func:`metal_rough_to_diffuse_specular`, used by the training loaders on metal/rough
datasets). :func:`diffuse_specular_to_metal_rough` inverts it for ``surfacenet capture
--workflow metal-rough``, and :func:`pack_orm` builds the glTF/Unreal ORM texture.

The inverse (forward conversion for capture)
--------------------------------------------
Three colour channels of ``d`` and ``s`` give six equations for four unknowns, so the solution
goes through one scalar brightness, as the Khronos KHR_materials_pbrSpecularGlossiness ->
metal/rough converters do (glTF-Transform, the Khronos sample "convert between workflows"):
with ``D = L(d)`` and ``S = L(s)``, ``L(b) = D / (1 - m)`` and
``S (1 - m) = F0_d (1 - m)**2 + D m``, i.e. the quadratic

    F0_d m**2 + (D + S - 2 F0_d) m + (F0_d - S) = 0,

whose larger root is ``m``. Base colour is then ``d / (1 - m)`` (exact where ``m`` is small) or
``(s - F0_d (1 - m)) / m`` (exact where ``m`` is large), blended with weight ``m**2`` as the
Khronos converter does, and clipped to [0, 1].

Two choices differ from the Khronos code, both so that the conversion inverts *this* forward
model exactly:

* ``L`` is linear Rec. 709 luminance (:data:`~surfacenet_cli.colorspace.REC709_LUMA`), not the
  "perceived brightness" ``sqrt(0.299 r**2 + 0.587 g**2 + 0.114 b**2)``: the forward model is
  linear in ``b`` for a fixed ``m``, so with a linear ``L`` the quadratic holds exactly for every
  ``(d, s)`` the forward model produces, and the round trip metal/rough -> (d, s) ->
  metal/rough returns ``b`` and ``m`` (up to rounding) for coloured, partly metallic pixels too;
  with the perceived brightness it does so only for grey ones.
* No ``(1 - max(s)) / (1 - F0_d)`` energy factor on the diffuse: the glTF BRDF dims the
  diffuse lobe by ``1 - F0_d`` and the spec/gloss extension by ``1 - max(s)``, but our renderer
  uses ``d`` as it is, so the factor would make the conversion disagree with our own forward
  model.

Where ``S <= F0_d`` the pixel is a dielectric (``m = 0``, ``b = d``), as in the Khronos code.
(``S`` within 1e-6 of 0.04 counts as equal, for rounding.) That also settles the one place the
forward model is not invertible: a base colour darker than ``F0_d`` (``L(b) <= 0.04``) gives
``S <= F0_d`` for every ``m``, and a dark metal and a dark dielectric can give the same
luminances; such pixels come back as dielectrics. Everywhere else (``m = 0``, or
``L(b) > 0.04``) the conversion inverts the forward model.

The inverse is discontinuous at ``S = F0_d`` for dark pixels (``D < F0_d``): there the only
exact solution of a specular slightly above 0.04 is ``m`` near ``1 - D / 0.04``, so a dark
dielectric whose predicted F0 is just above 0.04 gets a sizeable metalness over a very dark
base colour. It renders the same (exactly so in our model) but shows in the metallic map; the
Khronos converters behave the same way.

Predicted maps are not on the metal/rough manifold in general: a dielectric F0 other than 0.04
(the model predicts grey F0 of 0.02-0.08 for plastics, stone, wood) becomes a little
metalness (F0 = 0.06 over a diffuse of 0.5: ``m`` = 0.04), and a coloured F0 over a bright
diffuse is split by luminance; glTF's KHR_materials_specular would be needed to represent
those exactly.

Occlusion
---------
The ORM map's R (ambient occlusion) is 1 everywhere: the model does not estimate occlusion and
1 is glTF's neutral value (what a viewer assumes without an occlusion texture). An occlusion
derived from the height map was not used: it would depend on the height's absolute scale, which
normals give only up to the uncertainty of their slopes, and the photo's own shading already
darkens the cavities in the estimated diffuse.

Numpy only (no torch): used on the capture path and by the training loaders.
"""

from __future__ import annotations

import numpy as np

from .colorspace import REC709_LUMA

__all__ = [
    "DIELECTRIC_F0",
    "ORM_OCCLUSION",
    "metal_rough_to_diffuse_specular",
    "diffuse_specular_to_metal_rough",
    "pack_orm",
]

#: Specular F0 of every dielectric in the metal/rough workflow (glTF 2.0, Unreal): 4 %.
DIELECTRIC_F0 = 0.04

#: The occlusion written into the R channel of ORM maps (not estimated; see the module docstring).
ORM_OCCLUSION = 1.0

# Below this, a denominator of the base colour formulas is replaced by it. The blend weight of
# the formula that divides by it is then at most (1 - 1e-6)**2 or 1e-12, so the clamp only ever
# touches a formula that does not count.
_EPS = 1e-6


# A specular luminance this close to 0.04 is 0.04 (rounding of the luminance sum in float32);
# without it a dark dielectric with F0 = 0.04 could land on the other root (see the docstring).
_DIELECTRIC_TOLERANCE = 1e-6


def _float(x) -> np.ndarray:
    a = np.asarray(x)
    return a if a.dtype in (np.float32, np.float64) else a.astype(np.float32)


def metal_rough_to_diffuse_specular(basecolor: np.ndarray, metallic: np.ndarray | float
                                    ) -> tuple[np.ndarray, np.ndarray]:
    """Metal/rough -> diffuse/specular (linear values): the inverse the training loaders use.

    ``diffuse = basecolor (1 - m)``, ``specular = 0.04 (1 - m) + basecolor m`` per channel.

    Args:
        basecolor: ``(..., 3)`` LINEAR base colour (decode sRGB files first) in [0, 1].
        metallic: ``(..., 1)`` or anything broadcasting against ``basecolor``; clipped to [0, 1].

    Returns:
        ``(diffuse, specular)``, each of ``basecolor``'s shape, float32 (float64 if the base
        colour is float64).
    """
    b = _float(basecolor)
    m = np.clip(np.asarray(metallic, dtype=b.dtype), 0.0, 1.0)
    diffuse = b * (1.0 - m)
    specular = DIELECTRIC_F0 * (1.0 - m) + b * m
    return (np.broadcast_to(diffuse, b.shape).astype(b.dtype),
            np.broadcast_to(specular, b.shape).astype(b.dtype))


def diffuse_specular_to_metal_rough(diffuse: np.ndarray, specular: np.ndarray
                                    ) -> tuple[np.ndarray, np.ndarray]:
    """Diffuse/specular -> metal/rough per pixel (the method in the module docstring).

    Args:
        diffuse: ``(..., 3)`` linear diffuse albedo; clipped to [0, 1].
        specular: ``(..., 3)`` linear specular F0; clipped to [0, 1].

    Returns:
        ``(basecolor (..., 3), metallic (..., 1))``, linear, both in [0, 1], float32 (float64
        for float64 inputs). Inverts :func:`metal_rough_to_diffuse_specular` wherever
        ``metallic == 0`` or the base colour's luminance exceeds 0.04.

    Raises:
        ValueError: the shapes differ or the last axis is not 3.
    """
    d, s = _float(diffuse), _float(specular)
    if d.shape != s.shape or d.shape[-1:] != (3,):
        raise ValueError(f"diffuse and specular must both be (..., 3); got {d.shape} and {s.shape}")
    dtype = np.result_type(d, s)
    d = np.clip(d.astype(dtype, copy=False), 0.0, 1.0)
    s = np.clip(s.astype(dtype, copy=False), 0.0, 1.0)
    luma = np.asarray(REC709_LUMA, dtype)
    lum_d = (d @ luma)[..., None]
    lum_s = (s @ luma)[..., None]

    # a m^2 + b m + c = 0 with a = F0_d > 0; for S > F0_d, c < 0 and the roots have opposite
    # signs, so the larger root is the metalness. Written in the form without cancellation for
    # either sign of b (b + sqrt(...) > 0 when b >= 0; -b + sqrt(...) > 0 when b < 0).
    a = DIELECTRIC_F0
    b = lum_d + lum_s - 2.0 * DIELECTRIC_F0
    c = DIELECTRIC_F0 - lum_s
    root = np.sqrt(np.maximum(b * b - 4.0 * a * c, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        m = np.where(b >= 0, -2.0 * c / (b + root), (root - b) / (2.0 * a))
    m = np.where(lum_s > DIELECTRIC_F0 + _DIELECTRIC_TOLERANCE, m, 0.0)
    m = np.clip(np.nan_to_num(m, nan=0.0), 0.0, 1.0).astype(dtype)

    from_diffuse = d / np.maximum(1.0 - m, _EPS)
    from_specular = (s - DIELECTRIC_F0 * (1.0 - m)) / np.maximum(m, _EPS)
    weight = m * m
    base = from_diffuse * (1.0 - weight) + from_specular * weight
    return np.clip(base, 0.0, 1.0).astype(dtype), m


def pack_orm(roughness: np.ndarray, metallic: np.ndarray, occlusion: np.ndarray | float = ORM_OCCLUSION
             ) -> np.ndarray:
    """The glTF/Unreal ORM texture: R occlusion, G roughness, B metallic (all linear).

    Args:
        roughness: ``(..., 1)`` perceptual roughness in [0, 1].
        metallic: ``(..., 1)`` metalness in [0, 1].
        occlusion: ``(..., 1)`` or a scalar; :data:`ORM_OCCLUSION` (1, not estimated) by default.

    Returns:
        ``(..., 3)`` of the roughness's dtype (float32 for non-float input).
    """
    r = _float(roughness)
    m = np.asarray(metallic, dtype=r.dtype)
    if r.shape[-1:] != (1,) or m.shape != r.shape:
        raise ValueError(f"roughness and metallic must both be (..., 1); got {r.shape} and {m.shape}")
    o = np.broadcast_to(np.asarray(occlusion, dtype=r.dtype), r.shape)
    return np.concatenate([o, r, m], axis=-1)
