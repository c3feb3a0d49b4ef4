"""Random procedural SVBRDFs: :func:`generate_material` and the :data:`FAMILIES` registry.

A material is drawn from one structural family (:mod:`.families`); when no family is asked for,
a second material of another family may be mixed in through a noise- or height-driven mask, as
in Deschaintre et al.'s training set. A finishing pass adds grime and cavity darkening, applies
one of the 8 square symmetries, clamps every map to its physical range, and derives the normal
map from the height map.

Normal-from-height convention
-----------------------------
Height ``h`` is stored normalised to ``[0, 1]`` with ``height_scale`` = the relief of that range
in units of the texture width (so ``height_scale * h`` is the physical height and a slope of 1 is
45°). Image row 0 is the top of the texture and tangent-space +Y points *up* the image (OpenGL),
so with ``x`` = column and ``r`` = row::

    n ∝ (-s ∂h/∂x, +s ∂h/∂r, 1),   s = height_scale * size   (derivatives per pixel)

The sign of the Y term is positive because moving *up* the image decreases ``r``: on the upper
flank of a bump the height grows with ``r``, and the normal leans towards +Y. Derivatives are
periodic central differences (the maps tile).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...conventions import CHANNEL_SLICES, MAP_NAMES, TOTAL_CHANNELS
from .families import FAMILY_DESCRIPTIONS, FAMILY_FUNCTIONS, FAMILY_METAL, FamilyFn, Layer, mix_layers
from .noise import blur, fbm, smoothstep

__all__ = [
    "Material",
    "FamilySpec",
    "FAMILIES",
    "family_names",
    "get_family",
    "generate_material",
    "height_to_normal",
    "to_svbrdf_array",
    "to_svbrdf_tensor",
    "DEFAULT_MIX_PROBABILITY",
    "GENERATOR_VERSION",
    "ROUGHNESS_RANGE",
    "MAX_ALBEDO",
]

#: Bumped whenever the same seed starts giving different maps (for caches keyed by seed).
GENERATOR_VERSION = 1

#: Probability that a material drawn without a family is a mix of two families.
DEFAULT_MIX_PROBABILITY = 0.25

#: Roughness is clamped to this range: below ~0.05 the GGX lobe is narrower than a pixel.
ROUGHNESS_RANGE: tuple[float, float] = (0.05, 1.0)

#: Highest diffuse albedo (fresh snow is ~0.9; white paint and chalk ~0.8).
MAX_ALBEDO = 0.9
_ALBEDO_KNEE = 0.65

_F32 = np.float32


@dataclass(frozen=True)
class FamilySpec:
    """A structural family.

    Attributes:
        name: registry key.
        description: one line.
        fn: ``(rng, size) -> Layer``.
        metal: ``"never"`` (dielectric everywhere), ``"always"`` (metal everywhere) or
            ``"sometimes"`` (some draws or some regions are metal).
    """

    name: str
    description: str
    fn: FamilyFn
    metal: str


#: Family name -> :class:`FamilySpec`. Use :func:`get_family` for a checked lookup.
FAMILIES: dict[str, FamilySpec] = {
    name: FamilySpec(name, FAMILY_DESCRIPTIONS[name], fn, FAMILY_METAL.get(name, "never"))
    for name, fn in FAMILY_FUNCTIONS.items()
}


def family_names() -> tuple[str, ...]:
    """Names of all families, in registry order."""
    return tuple(FAMILIES)


def get_family(name: str) -> FamilySpec:
    """The family called ``name``; raises ``ValueError`` listing the valid names."""
    try:
        return FAMILIES[name]
    except KeyError:
        raise ValueError(f"unknown material family {name!r}; valid families: {', '.join(FAMILIES)}") from None


@dataclass(frozen=True, eq=False)
class Material:
    """One procedural SVBRDF, maps channels-last, float32, in the :mod:`~surfacenet_cli.conventions`.

    Attributes:
        diffuse: ``(H, W, 3)`` linear albedo in [0, 1].
        normal: ``(H, W, 3)`` unit tangent-space normal, +Y up (OpenGL), z > 0.
        roughness: ``(H, W, 1)`` perceptual roughness in :data:`ROUGHNESS_RANGE`.
        specular: ``(H, W, 3)`` linear F0 in [0, 1].
        height: ``(H, W, 1)`` height normalised to [0, 1].
        family: the main family's name.
        seed: the seed it was generated from.
        height_scale: relief of the [0, 1] height range, in texture widths (see module doc).
        mixed_with: the second family when two were mixed, else ``None``.
    """

    diffuse: np.ndarray
    normal: np.ndarray
    roughness: np.ndarray
    specular: np.ndarray
    height: np.ndarray
    family: str
    seed: int
    height_scale: float
    mixed_with: str | None = None

    def __post_init__(self) -> None:
        # A value object: its maps are read-only (copy one to edit it).
        for name in (*MAP_NAMES, "height"):
            getattr(self, name).setflags(write=False)

    @property
    def size(self) -> int:
        return int(self.diffuse.shape[0])

    def maps(self) -> dict[str, np.ndarray]:
        """The four SVBRDF maps by name, in :data:`~surfacenet_cli.conventions.MAP_NAMES` order."""
        return {name: getattr(self, name) for name in MAP_NAMES}


def height_to_normal(height: np.ndarray, height_scale: float) -> np.ndarray:
    """Unit normals from a height map (convention in the module docstring).

    Args:
        height: ``(H, W)`` or ``(H, W, 1)`` height, any units; multiplied by ``height_scale``
            it must be in texture widths (the texture spans 1 along its width).
        height_scale: see above.

    Returns:
        ``(H, W, 3)`` float32 unit normals, z > 0, +Y up the image.
    """
    h = np.asarray(height, dtype=_F32)
    if h.ndim == 3:
        h = h[..., 0]
    s = np.float32(height_scale * h.shape[1])
    dx = (np.roll(h, -1, axis=1) - np.roll(h, 1, axis=1)) * (0.5 * s)
    dr = (np.roll(h, -1, axis=0) - np.roll(h, 1, axis=0)) * (0.5 * s)
    n = np.stack([-dx, dr, np.ones_like(h)], axis=-1)
    n /= np.sqrt((n * n).sum(axis=-1, keepdims=True))
    return n.astype(_F32)


def _mix_mask(rng: np.random.Generator, a: Layer, b: Layer, size: int) -> np.ndarray:
    """``(H, W)`` mask in [0, 1] saying where ``b`` replaces ``a``.

    Either plain noise patches, or height-driven: ``b`` settles in ``a``'s hollows (dirt, sand,
    moss in joints) or ``b`` shows where it stands higher than ``a``.
    """
    noise = fbm(rng, size, rng.uniform(2, 6), 4, rng.uniform(0.35, 0.55))
    kind = rng.random()
    if kind < 0.4:
        field = noise
    else:
        ha = (a.height - a.height.mean()) / (a.height.std() + 1e-9)
        hb = (b.height - b.height.mean()) / (b.height.std() + 1e-9)
        field = (-ha if kind < 0.75 else hb - ha) + rng.uniform(0.3, 1.0) * noise
        field = (field - field.mean()) / (field.std() + 1e-9)
    threshold = rng.uniform(-0.8, 1.0)
    soft = rng.uniform(0.02, 0.3)
    return smoothstep(threshold - soft, threshold + soft, field)


_SYMMETRIES = 8


def _orient(x: np.ndarray, k: int) -> np.ndarray:
    """One of the 8 symmetries of the square (``k`` in [0, 8)) applied to an ``(H, W, ...)`` map."""
    x = np.rot90(x, k % 4, axes=(0, 1))
    return np.ascontiguousarray(x[:, ::-1] if k >= 4 else x)


def _finish(rng: np.random.Generator, layer: Layer, size: int) -> Layer:
    """Variation shared by all families, then clamps to the physical ranges.

    - brightness: one log-normal albedo gain per material (real sets hold many dark materials),
      never brightening past 0.8;
    - gloss: roughness raised to a random power (keeps its structure, widens the range);
    - grime (half the draws): a dielectric dirt film, darker, rougher, F0 towards 0.035;
    - wetness (a few draws): water in the hollows, darker and nearly mirror-smooth;
    - occlusion baked into the albedo in crevices, as scanned and artist materials have it.
    """
    diffuse, rough, spec, h = layer.diffuse, layer.roughness, layer.specular, layer.height
    gain = np.exp(rng.normal(-0.1, 0.3))
    diffuse = diffuse * np.float32(min(gain, max(1.0, 0.8 / max(float(diffuse.max()), 1e-3))))
    rough = np.clip(rough, 0.0, 1.0) ** np.float32(np.exp(rng.normal(0.1, 0.25)))
    if rng.random() < 0.5:
        grime = smoothstep(-0.5, 2.0, fbm(rng, size, rng.uniform(2, 6), 5)) * rng.uniform(0.1, 0.4)
        tint = np.array([0.9, 0.85, 0.75], _F32)
        diffuse = diffuse * (1 - grime[..., None] * (1 - 0.5 * tint))
        rough = rough + 0.3 * grime
        spec = spec + grime[..., None] * (0.035 - spec)
    relief = float(h.max() - h.min())
    if relief > 0 and rng.random() < 0.08:
        low = (h.mean() - h) / (h.std() + 1e-9) + 0.5 * fbm(rng, size, rng.uniform(2, 6), 3)
        wet = smoothstep(-0.2, 0.2, low - rng.uniform(-1.0, 1.0))
        diffuse = diffuse * (1 - rng.uniform(0.2, 0.45) * wet)[..., None]
        rough = rough + wet * (rng.uniform(0.05, 0.15) - rough)
        spec = spec + wet[..., None] * (0.02 - spec) * (spec < 0.1)  # water film F0 0.02 on dielectrics
        level = float(h.min()) + rng.uniform(0.05, 0.35) * relief
        h = h + wet * np.maximum(level - h, 0.0)  # puddles: water fills the hollows up to a level
    if relief > 0:
        crevice = np.clip((blur(h, 3.0 * size / 256) - h) / (0.3 * relief), 0, 1)
        diffuse = diffuse * (1 - rng.uniform(0.0, 0.35) * crevice)[..., None]
    # Soft knee: bright albedos approach MAX_ALBEDO smoothly instead of clipping flat.
    over = np.maximum(diffuse - _ALBEDO_KNEE, 0.0)
    diffuse = np.minimum(diffuse, _ALBEDO_KNEE) + over / (1.0 + over / (MAX_ALBEDO - _ALBEDO_KNEE))
    return Layer(
        np.clip(diffuse, 0.0, MAX_ALBEDO).astype(_F32),
        np.clip(spec, 0.0, 1.0).astype(_F32),
        np.clip(rough, *ROUGHNESS_RANGE).astype(_F32),
        np.asarray(h, _F32),
    )


def generate_material(
    seed: int,
    size: int = 256,
    family: str | None = None,
    *,
    mix_probability: float | None = None,
) -> Material:
    """A random, physically plausible SVBRDF with its height map.

    Args:
        seed: any non-negative integer; the same ``(seed, size, family, mix_probability)`` gives
            bit-identical maps. The same seed at another size draws the same family, mix and
            parameters (a similar material), not a resampled copy of the same pixels.
        size: side in pixels (square maps), at least 16.
        family: a name in :data:`FAMILIES`, or ``None`` for a random family.
        mix_probability: chance of mixing in a second family through a mask; defaults to
            :data:`DEFAULT_MIX_PROBABILITY` when ``family`` is ``None`` and to 0 when a family is
            named (so that asking for ``"bricks"`` gives bricks).

    Returns:
        A :class:`Material`.

    Raises:
        ValueError: unknown ``family``, ``size`` < 16 or a negative ``seed``.
    """
    if family is not None:
        get_family(family)
    if size < 16:
        raise ValueError(f"material size must be at least 16 pixels, got {size}")
    if seed < 0:
        raise ValueError(f"seed must be non-negative, got {seed}")
    # The choices come first, each stage then draws from its own stream: the family, the mix and
    # the orientation do not depend on the size or on what another stage drew.
    choices, rng_a, rng_b, rng_mask, rng_finish = (
        np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(5)
    )
    names = family_names()
    name = family if family is not None else names[int(choices.integers(len(names)))]
    if mix_probability is None:
        mix_probability = DEFAULT_MIX_PROBABILITY if family is None else 0.0
    others = [n for n in names if n != name]
    mixed_with = others[int(choices.integers(len(others)))] if choices.random() < mix_probability else None
    k = int(choices.integers(_SYMMETRIES))

    layer = FAMILIES[name].fn(rng_a, size)
    if mixed_with is not None:
        other = FAMILIES[mixed_with].fn(rng_b, size)
        layer = mix_layers(layer, other, _mix_mask(rng_mask, layer, other, size))
    layer = _finish(rng_finish, layer, size)
    height = _orient(layer.height, k)
    lo, hi = float(height.min()), float(height.max())
    scale = hi - lo
    height01 = (height - lo) / scale if scale > 0 else np.zeros_like(height)
    height01 = height01.astype(_F32)
    return Material(
        diffuse=_orient(layer.diffuse, k),
        normal=height_to_normal(height01, scale),
        roughness=_orient(layer.roughness, k)[..., None],
        specular=_orient(layer.specular, k),
        height=height01[..., None],
        family=name,
        seed=int(seed),
        height_scale=scale,
        mixed_with=mixed_with,
    )


def to_svbrdf_array(material: Material) -> np.ndarray:
    """The four maps stacked channels-first: ``(10, H, W)`` float32 in conventions order."""
    size = material.size
    out = np.empty((TOTAL_CHANNELS, size, size), dtype=_F32)
    for name, values in material.maps().items():
        out[CHANNEL_SLICES[name]] = np.moveaxis(values, -1, 0)
    return out


def to_svbrdf_tensor(material: Material):
    """:func:`to_svbrdf_array` as a torch tensor ``(10, H, W)`` float32 (imports torch)."""
    import torch

    return torch.from_numpy(to_svbrdf_array(material))
