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

Derived maps (capture output only)
----------------------------------
Computed by ``surfacenet capture`` from the four maps above (:mod:`surfacenet_cli.pbr`,
:mod:`surfacenet_cli.height`); never model outputs, never stacked into tensors.

=========  ========  ======================================  ====================  ================
map        channels  meaning and range                       PNG / TIFF            EXR
=========  ========  ======================================  ====================  ================
basecolor  3         metal/rough base colour, linear RGB in  sRGB-encoded          linear
                     [0, 1]
metallic   1         metalness in [0, 1]                     linear grey           linear
orm        3         R occlusion (always 1: not estimated),  linear RGB            linear
                     G roughness, B metallic (glTF/Unreal)
height     1         height integrated from the normals,     linear grey, always   float32, always
                     scaled to [0, 1] (below)                16-bit                (also ``exr``)
=========  ========  ======================================  ====================  ================

Height: ``z = value * height_scale + height_offset`` is the surface height in units of the
pixel pitch (the width of one map pixel), with zero mean over the map; both numbers are in the
file's metadata (:data:`HEIGHT_SCALE_KEY`, :data:`HEIGHT_OFFSET_KEY`). It is written at 16 bits
or in float32 whatever ``--format`` says, because an 8-bit or half-float height terraces.

Workflows (:data:`WORKFLOWS`) name sets of maps: ``spec-rough`` (the default: the four model
maps) and ``metal-rough`` (``basecolor metallic roughness normal orm``, what glTF and Unreal
want).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = [
    "Encoding",
    "MapSpec",
    "MAPS",
    "MAP_NAMES",
    "DERIVED_MAPS",
    "OUTPUT_MAPS",
    "OUTPUT_MAP_NAMES",
    "DERIVED_FROM",
    "ORM_CHANNELS",
    "HEIGHT_SCALE_KEY",
    "HEIGHT_OFFSET_KEY",
    "WORKFLOWS",
    "DEFAULT_WORKFLOW",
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
        high_precision: written as 16-bit in integer files and float32 in EXR whatever the
            format's own depth (the height map: 8 bits or half floats would terrace it).
    """

    name: str
    channels: int
    integer_encoding: Encoding
    float_encoding: Literal["linear", "normal_xyz"]
    value_range: tuple[float, float]
    neutral: tuple[float, ...]
    high_precision: bool = False


MAPS: dict[str, MapSpec] = {
    "diffuse": MapSpec("diffuse", 3, "srgb", "linear", (0.0, 1.0), (0.5, 0.5, 0.5)),
    "normal": MapSpec("normal", 3, "normal", "normal_xyz", (-1.0, 1.0), (0.0, 0.0, 1.0)),
    "roughness": MapSpec("roughness", 1, "linear", "linear", (0.0, 1.0), (0.5,)),
    "specular": MapSpec("specular", 3, "srgb", "linear", (0.0, 1.0), (0.04, 0.04, 0.04)),
}

#: Canonical map order (channel order of stacked tensors and of the model output).
MAP_NAMES: tuple[str, ...] = tuple(MAPS)

#: Maps capture derives from the model's maps (see the module docstring).
DERIVED_MAPS: dict[str, MapSpec] = {
    "basecolor": MapSpec("basecolor", 3, "srgb", "linear", (0.0, 1.0), (0.5, 0.5, 0.5)),
    "metallic": MapSpec("metallic", 1, "linear", "linear", (0.0, 1.0), (0.0,)),
    "orm": MapSpec("orm", 3, "linear", "linear", (0.0, 1.0), (1.0, 0.5, 0.0)),
    "height": MapSpec("height", 1, "linear", "linear", (0.0, 1.0), (0.5,), high_precision=True),
}

#: Every map capture can write, model maps first; the order of ``--maps`` outputs.
OUTPUT_MAPS: dict[str, MapSpec] = {**MAPS, **DERIVED_MAPS}
OUTPUT_MAP_NAMES: tuple[str, ...] = tuple(OUTPUT_MAPS)

#: The model maps each derived map is computed from.
DERIVED_FROM: dict[str, tuple[str, ...]] = {
    "basecolor": ("diffuse", "specular"),
    "metallic": ("diffuse", "specular"),
    "orm": ("diffuse", "roughness", "specular"),
    "height": ("normal",),
}

#: What the R, G, B channels of the ``orm`` map hold (glTF ``occlusionTexture`` reads R,
#: ``metallicRoughnessTexture`` reads G and B).
ORM_CHANNELS: tuple[str, str, str] = ("occlusion", "roughness", "metallic")

#: Metadata of a height file: ``z = value * scale + offset`` in pixel pitches, zero mean.
HEIGHT_SCALE_KEY = "surfacenet:height_scale"
HEIGHT_OFFSET_KEY = "surfacenet:height_offset"

#: ``--workflow`` names -> the maps they write.
WORKFLOWS: dict[str, tuple[str, ...]] = {
    "spec-rough": MAP_NAMES,
    "metal-rough": ("basecolor", "metallic", "roughness", "normal", "orm"),
}
DEFAULT_WORKFLOW = "spec-rough"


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
    """The spec of map ``name`` (model or derived); raises ``ValueError`` listing the valid names."""
    try:
        return OUTPUT_MAPS[name]
    except KeyError:
        raise ValueError(f"unknown map {name!r}; valid maps: {', '.join(OUTPUT_MAP_NAMES)}") from None


def output_filename(stem: str, map_name: str, extension: str) -> str:
    """File name of one output map: ``{stem}_{map}.{ext}``."""
    return f"{stem}_{map_name}.{extension.lstrip('.')}"


def roughness_to_alpha(roughness):
    """GGX alpha from perceptual roughness: ``alpha = r**2`` (works on floats, numpy, torch)."""
    return roughness * roughness
