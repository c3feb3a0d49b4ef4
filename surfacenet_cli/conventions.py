"""The SVBRDF map conventions: the one place that defines them.

Every other module (I/O, capture, renderer, datasets, networks, export) reads names, channel
counts, channel order, value ranges and file encodings from here.

In memory
---------
A material is four maps, float32, linear:

=========  ========  =================================================================
map        channels  meaning and range
=========  ========  =================================================================
diffuse    3         diffuse albedo, linear RGB in [0, 1]
normal     3         unit tangent-space normal (x, y, z) in [-1, 1], z > 0, +Y up (OpenGL)
roughness  1         perceptual roughness r in [0, 1]; GGX alpha = r**2
specular   3         specular albedo (F0), linear RGB in [0, 1]
=========  ========  =================================================================

Arrays are channels-last ``(H, W, C)`` on the numpy/capture side; torch code stacks the maps
channels-first into one ``(B, 10, H, W)`` tensor in the order of :data:`MAP_NAMES`
(slices in :data:`CHANNEL_SLICES`).

On disk
-------
=========  =====================================  =========================================
map        PNG / TIFF (8 or 16 bit)               EXR (half by default, float on request)
=========  =====================================  =========================================
diffuse    sRGB-encoded                           linear
normal     (n + 1) / 2                            raw XYZ in [-1, 1]
roughness  linear grey (one channel)              linear (one channel)
specular   sRGB-encoded                           linear
=========  =====================================  =========================================

``--normal-convention directx`` flips the green (Y) channel on output only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = [
    "Encoding",
    "MapSpec",
    "MAPS",
    "MAP_NAMES",
    "CHANNEL_SLICES",
    "TOTAL_CHANNELS",
    "NORMAL_CONVENTIONS",
    "DEFAULT_NORMAL_CONVENTION",
    "map_spec",
    "output_filename",
    "roughness_to_alpha",
]

#: How a map's values are stored in an integer (PNG/TIFF) file.
#: ``srgb``: sRGB transfer function; ``linear``: as is; ``normal``: (n + 1) / 2.
Encoding = Literal["srgb", "linear", "normal"]


@dataclass(frozen=True)
class MapSpec:
    """One output map.

    Attributes:
        name: the map's name, also the suffix of its file (``{stem}_{name}.{ext}``).
        channels: 1 or 3.
        integer_encoding: encoding in 8/16-bit files (PNG, TIFF).
        float_encoding: encoding in float files (EXR): ``linear`` or, for normals, raw XYZ
            (``normal_xyz``).
        value_range: range of the in-memory values.
        neutral: the value of a "blank" map (flat normal, mid roughness, ...), used by the
            trivial baseline and by tests.
    """

    name: str
    channels: int
    integer_encoding: Encoding
    float_encoding: Literal["linear", "normal_xyz"]
    value_range: tuple[float, float]
    neutral: tuple[float, ...]


MAPS: dict[str, MapSpec] = {
    "diffuse": MapSpec("diffuse", 3, "srgb", "linear", (0.0, 1.0), (0.5, 0.5, 0.5)),
    "normal": MapSpec("normal", 3, "normal", "normal_xyz", (-1.0, 1.0), (0.0, 0.0, 1.0)),
    "roughness": MapSpec("roughness", 1, "linear", "linear", (0.0, 1.0), (0.5,)),
    "specular": MapSpec("specular", 3, "srgb", "linear", (0.0, 1.0), (0.04, 0.04, 0.04)),
}

#: Canonical map order (channel order of stacked tensors and of the model output).
MAP_NAMES: tuple[str, ...] = tuple(MAPS)


def _slices() -> dict[str, slice]:
    out, start = {}, 0
    for name in MAP_NAMES:
        out[name] = slice(start, start + MAPS[name].channels)
        start += MAPS[name].channels
    return out


#: Channel slice of each map in a stacked ``(B, 10, H, W)`` / ``(H, W, 10)`` array.
CHANNEL_SLICES: dict[str, slice] = _slices()
TOTAL_CHANNELS: int = sum(spec.channels for spec in MAPS.values())

NORMAL_CONVENTIONS: tuple[str, ...] = ("opengl", "directx")
DEFAULT_NORMAL_CONVENTION = "opengl"


def map_spec(name: str) -> MapSpec:
    """The spec of map ``name``; raises ``ValueError`` listing the valid names."""
    try:
        return MAPS[name]
    except KeyError:
        raise ValueError(f"unknown map {name!r}; valid maps: {', '.join(MAP_NAMES)}") from None


def output_filename(stem: str, map_name: str, extension: str) -> str:
    """File name of one output map: ``{stem}_{map}.{ext}``."""
    return f"{stem}_{map_name}.{extension.lstrip('.')}"


def roughness_to_alpha(roughness):
    """GGX alpha from perceptual roughness: ``alpha = r**2`` (works on floats, numpy, torch)."""
    return roughness * roughness
