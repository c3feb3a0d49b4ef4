"""Colour palettes and metal reflectances for the procedural materials.

Dielectric palettes are written as sRGB 8-bit triplets (the way colours are picked from photos)
and converted to linear RGB once, at import. Natural albedos are moderately saturated and lie
mostly within 0.03–0.8 linear; :func:`pick_colour` keeps its jittered colours inside that band.

Metal reflectances are linear F0 at normal incidence (the usual real-time rendering tables,
e.g. Hoffman, "Physics and Math of Shading", SIGGRAPH 2013–2015 course notes).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "srgb8_to_linear",
    "PALETTES",
    "METALS",
    "DIELECTRIC_F0",
    "ALBEDO_RANGE",
    "pick_colour",
    "pick_metal",
]

#: Lowest/highest linear albedo a jittered dielectric colour may take.
ALBEDO_RANGE: tuple[float, float] = (0.025, 0.8)

#: Range of dielectric specular (F0, grey): 0.02 (water, fabric) to 0.08 (gems, glazes).
DIELECTRIC_F0: tuple[float, float] = (0.02, 0.08)


def srgb8_to_linear(rgb: np.ndarray) -> np.ndarray:
    """8-bit sRGB values (any shape, last axis RGB) to linear floats (IEC 61966-2-1 curve)."""
    c = np.asarray(rgb, dtype=np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


_SRGB8: dict[str, list[tuple[int, int, int]]] = {
    "brick": [(150, 62, 45), (168, 84, 58), (125, 55, 42), (180, 110, 80), (196, 150, 110),
              (110, 50, 40), (160, 100, 85), (140, 130, 120), (175, 75, 50), (95, 60, 50)],
    "mortar": [(190, 185, 175), (160, 155, 145), (205, 200, 190), (130, 125, 118), (175, 165, 150),
               (105, 100, 95)],
    "tile": [(235, 232, 225), (225, 210, 180), (60, 90, 150), (70, 120, 90), (180, 90, 60),
             (40, 40, 42), (150, 150, 150), (50, 120, 125), (215, 180, 80), (120, 40, 40),
             (200, 200, 205), (95, 135, 175)],
    "wood": [(175, 125, 80), (140, 95, 60), (110, 70, 45), (200, 160, 115), (90, 60, 40),
             (160, 110, 75), (215, 180, 135), (120, 85, 60), (185, 140, 100), (70, 45, 30)],
    "stone": [(130, 128, 122), (150, 140, 125), (110, 105, 100), (170, 160, 145), (95, 90, 88),
              (140, 120, 100), (180, 175, 165), (120, 110, 95), (160, 120, 95), (80, 80, 82)],
    "soil": [(140, 110, 80), (120, 95, 70), (160, 135, 100), (100, 85, 70), (170, 150, 120),
             (130, 115, 100), (150, 100, 70), (185, 165, 130)],
    "concrete": [(160, 158, 152), (180, 178, 170), (135, 133, 128), (200, 195, 185), (170, 160, 145),
                 (215, 210, 200), (120, 118, 115), (225, 215, 195), (190, 170, 150)],
    "fabric": [(60, 70, 110), (150, 40, 45), (50, 90, 60), (180, 170, 150), (90, 80, 70),
               (40, 40, 45), (200, 195, 185), (120, 60, 100), (200, 150, 60), (70, 110, 140),
               (160, 120, 90), (30, 45, 80), (170, 60, 40)],
    "leather": [(100, 60, 35), (60, 35, 25), (140, 90, 50), (30, 25, 22), (110, 35, 30),
                (170, 120, 80), (80, 70, 60), (45, 50, 60), (190, 160, 130)],
    "paint": [(200, 40, 35), (30, 80, 160), (40, 120, 70), (230, 230, 225), (240, 200, 60),
              (30, 30, 32), (120, 160, 180), (200, 120, 60), (150, 170, 120), (90, 50, 110),
              (220, 180, 170), (60, 140, 150), (180, 180, 175), (20, 60, 110), (130, 30, 35)],
    "terrazzo_base": [(225, 220, 210), (200, 198, 192), (170, 168, 165), (220, 200, 190),
                      (140, 140, 140), (235, 225, 205), (100, 100, 102)],
    "chips": [(245, 243, 238), (40, 40, 40), (120, 120, 118), (180, 80, 60), (90, 120, 90),
              (200, 170, 130), (160, 160, 170), (110, 70, 60), (230, 210, 170), (20, 20, 22)],
    "asphalt": [(35, 35, 36), (45, 44, 42), (55, 53, 50), (60, 60, 62)],
    "aggregate": [(150, 145, 140), (100, 98, 95), (180, 170, 160), (120, 105, 90), (70, 68, 65),
                  (200, 195, 185)],
    "rust": [(120, 55, 30), (140, 70, 35), (90, 45, 25), (160, 90, 50), (110, 60, 40)],
    "marble": [(235, 232, 228), (225, 222, 215), (170, 170, 172), (35, 35, 38), (70, 95, 75),
               (215, 175, 165), (225, 210, 185), (120, 115, 110)],
    "bark": [(90, 75, 60), (110, 95, 80), (70, 60, 50), (130, 125, 115), (60, 50, 42)],
    "sand": [(200, 180, 140), (180, 160, 125), (215, 200, 170), (160, 140, 110), (140, 130, 120),
             (190, 170, 150)],
    "lichen": [(150, 160, 90), (120, 130, 70), (190, 180, 120), (90, 110, 60), (170, 150, 80)],
}

#: Name -> ``(N, 3)`` float32 linear RGB palette.
PALETTES: dict[str, np.ndarray] = {name: srgb8_to_linear(np.array(v)) for name, v in _SRGB8.items()}

#: Metal name -> linear F0 RGB.
METALS: dict[str, tuple[float, float, float]] = {
    "gold": (1.000, 0.766, 0.336),
    "copper": (0.955, 0.638, 0.538),
    "brass": (0.910, 0.778, 0.423),
    "iron": (0.560, 0.570, 0.580),
    "aluminium": (0.913, 0.922, 0.924),
    "silver": (0.972, 0.960, 0.915),
    "titanium": (0.542, 0.497, 0.449),
    "chromium": (0.550, 0.556, 0.554),
    "nickel": (0.660, 0.609, 0.526),
}


def _palette(name: str) -> np.ndarray:
    try:
        return PALETTES[name]
    except KeyError:
        raise ValueError(f"unknown palette {name!r}; valid palettes: {', '.join(PALETTES)}") from None


def pick_colour(rng: np.random.Generator, palette: str, spread: float = 0.15) -> np.ndarray:
    """A natural colour near one of ``palette``'s entries: linear RGB ``(3,)`` float32.

    The colour is blended a little towards a second palette entry, scaled in brightness by a
    log-normal factor of width ``spread`` and tinted per channel by a third of that, then clamped
    to :data:`ALBEDO_RANGE`.
    """
    pal = _palette(palette)
    a = pal[rng.integers(len(pal))]
    b = pal[rng.integers(len(pal))]
    c = a + rng.uniform(0.0, 0.3) * (b - a)
    c = c * np.exp(rng.normal(0.0, spread)) * np.exp(rng.normal(0.0, spread / 3.0, size=3))
    return np.clip(c, *ALBEDO_RANGE).astype(np.float32)


def pick_metal(rng: np.random.Generator, names: tuple[str, ...] | None = None) -> tuple[str, np.ndarray]:
    """A random metal: ``(name, F0 (3,) float32 linear)``, slightly varied (alloys, finish)."""
    names = tuple(METALS) if names is None else names
    name = names[rng.integers(len(names))]
    f0 = np.asarray(METALS[name], dtype=np.float32) * np.float32(rng.uniform(0.9, 1.0))
    return name, np.clip(f0, 0.0, 1.0).astype(np.float32)
