"""Loading ground-truth materials from disk: Deschaintre strips and material folders.

Numpy only (no torch): the torch datasets in :mod:`surfacenet_cli.training.datasets` and the
evaluation in :mod:`surfacenet_cli.training.evaluation` sit on top of this module.

Every loader returns a :class:`MaterialSample`: the four maps in the in-memory conventions of
:mod:`surfacenet_cli.conventions` (float32, linear, unit normals +Y up, perceptual roughness),
channels-last ``(H, W, C)``, plus, where the source has one, a photo of the material.

Layouts
-------
=============  ==========================================================================
layout         what is on disk
=============  ==========================================================================
strip          one image of 4 square tiles ``[normal | diffuse | roughness | specular]`` or
               5 tiles ``[render | normal | diffuse | roughness | specular]`` (Deschaintre
               et al.'s dataset format); tile encodings in :data:`STRIP_ENCODING`
authors        a folder with ``diffuse normal roughness specular`` images (the SurfaceNet
               authors' layout), same encodings as the strips; an optional ``render/``
               folder (or ``render.*`` file) holds photos of it
pbr            a folder with ``basecolor`` (sRGB), ``normal`` (OpenGL, (n+1)/2), ``roughness``
               and optional ``metallic`` (linear), optional ``material.json`` (the
               ``../shared/data/pbr/`` layout); metal/rough is converted (below)
named          common PBR file naming (``*_Color``, ``*_BaseColor``, ``*_Albedo``,
               ``*_NormalGL``, ``*_NormalDX``, ``*_Roughness``, ``*_Gloss``, ``*_Metalness``,
               ``*_ORM`` / ``*_ARM``), or capture's own output ``{stem}_{map}.{ext}``
=============  ==========================================================================

Metal/rough conversion (linear, after decoding basecolor from sRGB), by
:func:`surfacenet_cli.pbr.metal_rough_to_diffuse_specular` (the one definition, shared with the
capture's inverse)::

    diffuse  = basecolor * (1 - metallic)
    specular = 0.04 * (1 - metallic) + basecolor * metallic

Packed ORM/ARM textures hold ambient occlusion in R (ignored), roughness in G, metal in B.
Gloss maps are converted as roughness = 1 - gloss.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import io as sio
from ..colorspace import srgb_to_linear
from ..conventions import CHANNEL_SLICES, MAP_NAMES, MAPS, TOTAL_CHANNELS, Encoding
from ..errors import DatasetError, ImageReadError, SurfaceNetError
from ..pbr import DIELECTRIC_F0, metal_rough_to_diffuse_specular

__all__ = [
    "STRIP_MAP_ORDER",
    "STRIP_ENCODING",
    "DIELECTRIC_F0",
    "IMAGE_EXTENSIONS",
    "LAYOUTS",
    "MaterialSample",
    "read_pixels",
    "decode_map",
    "encode_map",
    "split_strip",
    "load_strip",
    "metal_rough_to_diffuse_specular",
    "detect_layout",
    "load_material_folder",
    "load_named_files",
    "load_material",
    "find_materials",
    "load_materials",
    "stack_maps",
    "unstack_maps",
    "downscale_maps",
    "normalize_normals",
    "green_contradicts_height",
]

#: Map order of the tiles in a Deschaintre strip (after the optional render tile).
STRIP_MAP_ORDER: tuple[str, ...] = ("normal", "diffuse", "roughness", "specular")

#: How each map is encoded in Deschaintre strips and in the authors' folders: the one place to
#: change should the renderer's fidelity work find another convention. The data README says
#: "maps stored linear; normal (n+1)/2".
STRIP_ENCODING: dict[str, Encoding] = {
    "normal": "normal",
    "diffuse": "linear",
    "roughness": "linear",
    "specular": "linear",
}

IMAGE_EXTENSIONS: tuple[str, ...] = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".exr", ".bmp", ".tga", ".webp")

# Clearly-flat normals have z = 1; a (n+1)/2-encoded 8-bit normal can round to z <= 0 at grazing
# slopes, which the renderer cannot shade, so z is kept at least this after decoding.
_MIN_NORMAL_Z = 1e-3


@dataclass(frozen=True)
class MaterialSample:
    """One ground-truth material.

    Attributes:
        name: material name (strip file stem or folder name).
        maps: ``{map name: (H, W, C) float32}`` in the in-memory conventions (linear; unit
            normals, +Y up; perceptual roughness, one channel).
        image: an optional photo of the material, ``(h, w, 3)`` float32 sRGB-encoded in [0, 1]
            (a strip's render tile, an authors' folder render), as stored.
        source: the path it was read from.
        layout: the layout name (one of :data:`LAYOUTS`).
    """

    name: str
    maps: Mapping[str, np.ndarray]
    image: np.ndarray | None = None
    source: str = ""
    layout: str = ""
    extra_images: tuple[np.ndarray, ...] = field(default=(), repr=False)

    @property
    def size(self) -> tuple[int, int]:
        """``(H, W)`` of the maps."""
        return self.maps["diffuse"].shape[:2]

    def stacked(self) -> np.ndarray:
        """The maps as one ``(H, W, 10)`` float32 array in :data:`MAP_NAMES` order."""
        return stack_maps(self.maps)


# ----------------------------------------------------------------------------------- pixels


def read_pixels(path: str | Path) -> np.ndarray:
    """Read an image's stored values, with no transfer function applied (:func:`io.read_pixels`).

    Returns:
        ``(H, W, C)`` float32: integer formats scaled to [0, 1], float formats as stored;
        C is the file's colour channel count (alpha dropped for 2 and 4 channels).

    Raises:
        ImageReadError: naming the file, when it is missing or cannot be decoded.
    """
    path = Path(path)
    if not path.is_file():
        raise ImageReadError(f"{path}: no such file")
    pixels = np.asarray(sio.read_pixels(path), dtype=np.float32)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    if pixels.shape[-1] in (2, 4):
        pixels = pixels[..., : pixels.shape[-1] - 1]
    if not np.all(np.isfinite(pixels)):
        raise ImageReadError(f"{path}: image has non-finite values")
    return pixels


def _channels(values: np.ndarray, channels: int) -> np.ndarray:
    """Grey -> RGB or RGB -> grey (mean), so that a map has its conventional channel count."""
    have = values.shape[-1]
    if have == channels:
        return values
    if channels == 1:
        return values.mean(axis=-1, keepdims=True)
    if have == 1:
        return np.repeat(values, channels, axis=-1)
    return values[..., :channels]


def normalize_normals(normal: np.ndarray) -> np.ndarray:
    """Unit normals with z kept positive; ``(..., 3)`` in, ``(..., 3)`` float32 out."""
    normal = np.asarray(normal, dtype=np.float32).copy()
    normal[..., 2] = np.maximum(normal[..., 2], _MIN_NORMAL_Z)
    return normal / np.linalg.norm(normal, axis=-1, keepdims=True)


def decode_map(values: np.ndarray, map_name: str, encoding: Encoding, *, normal_convention: str = "opengl") -> np.ndarray:
    """Stored values of one map -> the in-memory convention.

    Args:
        values: ``(H, W, C)`` stored values in [0, 1] (any channel count).
        map_name: one of :data:`MAP_NAMES`.
        encoding: ``srgb`` (sRGB transfer), ``linear`` or ``normal`` ((n + 1) / 2).
        normal_convention: ``opengl`` (+Y up) or ``directx`` (green flipped), normals only.

    Returns:
        ``(H, W, channels)`` float32 in the conventions (normals unit, z > 0).
    """
    spec = MAPS[map_name]
    values = np.asarray(values, dtype=np.float32)
    if encoding == "normal":
        if map_name != "normal":
            raise ValueError(f"encoding 'normal' is for the normal map, not {map_name!r}")
        normal = _channels(values, 3) * 2.0 - 1.0
        if normal_convention == "directx":
            normal[..., 1] = -normal[..., 1]
        elif normal_convention != "opengl":
            raise ValueError(f"unknown normal convention {normal_convention!r}; valid: opengl, directx")
        return normalize_normals(normal)
    if map_name == "normal":
        raise ValueError(f"the normal map must use encoding 'normal', got {encoding!r}")
    if encoding == "srgb":
        values = srgb_to_linear(np.clip(values, 0.0, 1.0))
    elif encoding != "linear":
        raise ValueError(f"unknown encoding {encoding!r}; valid: srgb, linear, normal")
    return np.clip(_channels(values, spec.channels), 0.0, 1.0).astype(np.float32)


def encode_map(values: np.ndarray, map_name: str, encoding: Encoding) -> np.ndarray:
    """In-memory map -> stored values in [0, 1] (inverse of :func:`decode_map` for OpenGL)."""
    from ..colorspace import linear_to_srgb

    values = np.asarray(values, dtype=np.float32)
    if encoding == "normal":
        return np.clip((values + 1.0) * 0.5, 0.0, 1.0)
    if encoding == "srgb":
        return np.clip(linear_to_srgb(np.clip(values, 0.0, 1.0)), 0.0, 1.0).astype(np.float32)
    return np.clip(values, 0.0, 1.0)


def stack_maps(maps: Mapping[str, np.ndarray]) -> np.ndarray:
    """``{map: (H, W, C)}`` -> ``(H, W, 10)`` float32 in :data:`MAP_NAMES` order."""
    return np.concatenate([np.asarray(maps[name], dtype=np.float32) for name in MAP_NAMES], axis=-1)


def unstack_maps(stacked: np.ndarray) -> dict[str, np.ndarray]:
    """``(H, W, 10)`` -> ``{map: (H, W, C)}`` (views, not copies)."""
    if stacked.shape[-1] != TOTAL_CHANNELS:
        raise ValueError(f"expected {TOTAL_CHANNELS} channels, got shape {stacked.shape}")
    return {name: stacked[..., sl] for name, sl in CHANNEL_SLICES.items()}


def downscale_maps(maps: Mapping[str, np.ndarray], factor: int) -> dict[str, np.ndarray]:
    """Box-filter every map by an integer ``factor`` (normals renormalised)."""
    if factor <= 1:
        return dict(maps)
    out = {}
    for name, values in maps.items():
        h, w, c = values.shape
        h2, w2 = h // factor, w // factor
        block = values[: h2 * factor, : w2 * factor].reshape(h2, factor, w2, factor, c).mean(axis=(1, 3))
        out[name] = normalize_normals(block) if name == "normal" else block.astype(np.float32)
    return out


# ----------------------------------------------------------------------------------- strips


def split_strip(pixels: np.ndarray, path: str | Path = "strip") -> tuple[np.ndarray | None, list[np.ndarray]]:
    """Cut a strip into ``(render or None, [normal, diffuse, roughness, specular] tiles)``.

    A strip is ``H`` high and ``4 H`` (maps only) or ``5 H`` (render first) wide.

    Raises:
        DatasetError: naming ``path``, when the width is neither 4 nor 5 times the height.
    """
    h, w = pixels.shape[:2]
    if h == 0 or w % h != 0 or w // h not in (4, 5):
        raise DatasetError(
            f"{path}: strip is {w}x{h}; expected 4 or 5 square tiles side by side (width 4x or 5x the height)"
        )
    tiles = [pixels[:, i * h : (i + 1) * h] for i in range(w // h)]
    render = tiles.pop(0) if len(tiles) == 5 else None
    return render, tiles


def load_strip(path: str | Path, *, encoding: Mapping[str, Encoding] | None = None) -> MaterialSample:
    """Load a Deschaintre strip (4 or 5 tiles; see :func:`split_strip`).

    Args:
        path: the strip image.
        encoding: map -> stored encoding; :data:`STRIP_ENCODING` by default.

    Returns:
        A :class:`MaterialSample` with ``image`` = the render tile (sRGB, as stored) if present.
    """
    path = Path(path)
    encoding = dict(STRIP_ENCODING if encoding is None else encoding)
    pixels = read_pixels(path)
    render, tiles = split_strip(pixels, path)
    maps = {name: decode_map(tile, name, encoding[name]) for name, tile in zip(STRIP_MAP_ORDER, tiles, strict=True)}
    image = None if render is None else np.clip(_channels(render, 3), 0.0, 1.0)
    return MaterialSample(name=path.stem, maps=maps, image=image, source=str(path), layout="strip")


# ----------------------------------------------------------------------------------- folders

#: Roles of files in a material folder, recognised from the tokens of their names (lower-cased,
#: split on anything not a letter or digit). Names are scanned from the right, because the map
#: kind comes last (``rusty_metal_04_disp_1k`` is a displacement map, not a metal map); at each
#: position the roles are tried in this order. ``None`` marks known maps that are not used.
_ROLE_TOKENS: tuple[tuple[str | None, tuple[tuple[str, ...], ...]], ...] = (
    (None, (("disp",), ("displacement",), ("height",), ("depth",), ("ao",), ("ambientocclusion",),
            ("occlusion",), ("opacity",), ("alpha",), ("bump",), ("emission",), ("emissive",),
            ("preview",), ("mask",), ("cavity",), ("id",), ("sphere",), ("render",))),
    ("normal_dx", (("normaldx",), ("nor", "dx"), ("normal", "dx"), ("normal", "directx"), ("nrm", "dx"))),
    ("normal", (("normalgl",), ("nor", "gl"), ("normal", "gl"), ("normal", "opengl"), ("nrm", "gl"),
                ("normal",), ("nor",), ("nrm",), ("normals",))),
    ("packed", (("orm",), ("arm",))),
    ("basecolor", (("base", "color"), ("base", "colour"), ("basecolor",), ("basecolour",), ("albedo",),
                   ("color",), ("colour",), ("col",))),
    ("diffuse", (("diffuse",), ("diff",))),
    ("specular", (("specular",), ("spec",))),
    ("roughness", (("roughness",), ("rough",), ("rgh",))),
    ("gloss", (("glossiness",), ("gloss",))),
    ("metallic", (("metallic",), ("metalness",), ("metal",))),
)

#: The layouts :func:`load_material_folder` understands.
LAYOUTS: tuple[str, ...] = ("strip", "authors", "pbr", "named")


def _image_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)


def _tokens(stem: str) -> list[str]:
    return [t for t in re.split(r"[^a-z0-9]+", stem.lower()) if t]


def _role(stem: str) -> str | None:
    """The map a file holds, from its name (see :data:`_ROLE_TOKENS`), or None."""
    tokens = _tokens(stem)
    for i in range(len(tokens) - 1, -1, -1):
        for role, alternatives in _ROLE_TOKENS:
            for alternative in alternatives:
                if tuple(tokens[i : i + len(alternative)]) == alternative:
                    return role
    return None


def _exact(files: Sequence[Path], stem: str) -> Path | None:
    matches = [p for p in files if p.stem.lower() == stem]
    return matches[0] if matches else None


def detect_layout(folder: str | Path) -> str | None:
    """The layout of a material folder (``authors``, ``pbr``, ``named``) or None if it is none."""
    folder = Path(folder)
    if not folder.is_dir():
        return None
    files = _image_files(folder)
    if all(_exact(files, name) for name in MAP_NAMES):
        return "authors"
    if _exact(files, "basecolor") and _exact(files, "normal") and _exact(files, "roughness"):
        return "pbr"
    roles = {_role(p.stem) for p in files}
    has_colour = bool(roles & {"basecolor", "diffuse"})
    has_rough = bool(roles & {"roughness", "gloss", "packed"})
    if has_colour and has_rough and roles & {"normal", "normal_dx"}:
        return "named"
    return None


def _read_json(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read material description ({exc})") from None
    if not isinstance(doc, dict):
        raise DatasetError(f"{path}: material description must be a JSON object")
    return doc


def _decode_file(path: Path, map_name: str, integer_encoding: Encoding, *, normal_convention: str = "opengl"):
    """Read one map file. Float files (EXR, float TIFF) hold linear values / raw XYZ normals."""
    pixels = read_pixels(path)
    if path.suffix.lower() == ".exr":
        if map_name == "normal":
            normal = _channels(pixels, 3).copy()
            if normal_convention == "directx":
                normal[..., 1] = -normal[..., 1]
            return normalize_normals(normal)
        integer_encoding = "linear"
    return decode_map(pixels, map_name, integer_encoding, normal_convention=normal_convention)


def _check_sizes(maps: Mapping[str, np.ndarray], folder: Path) -> None:
    sizes = {name: values.shape[:2] for name, values in maps.items()}
    if len(set(sizes.values())) != 1:
        listed = ", ".join(f"{name} {w}x{h}" for name, (h, w) in sizes.items())
        raise DatasetError(f"{folder}: maps differ in size ({listed})")


def _renders(folder: Path) -> list[np.ndarray]:
    candidates: list[Path] = []
    if (folder / "render").is_dir():
        candidates = _image_files(folder / "render")
    candidates += [p for p in _image_files(folder) if p.stem.lower() in ("render", "input", "photo")]
    return [np.clip(_channels(read_pixels(p), 3), 0.0, 1.0) for p in candidates]


def _written_by_surfacenet(path: Path) -> bool:
    try:
        return "surfacenet:encoding" in sio.read_metadata(path)
    except SurfaceNetError:
        return False


def _load_authors(folder: Path, encoding: Mapping[str, Encoding]) -> MaterialSample:
    files = _image_files(folder)
    maps = {}
    for name in MAP_NAMES:
        path = _exact(files, name)
        if _written_by_surfacenet(path):
            # Our own files (``surfacenet synth``, io.write_map) declare their encoding: the
            # conventions' (sRGB diffuse/specular in PNG), not the dataset's.
            values = sio.read_map(path, name)
            maps[name] = normalize_normals(values) if name == "normal" else np.clip(values, 0.0, 1.0)
        else:
            maps[name] = _decode_file(path, name, encoding[name])
    _check_sizes(maps, folder)
    renders = _renders(folder)
    return MaterialSample(
        name=folder.name,
        maps=maps,
        image=renders[0] if renders else None,
        source=str(folder),
        layout="authors",
        extra_images=tuple(renders[1:]),
    )


def _pbr_conventions(folder: Path) -> tuple[str, bool]:
    """(normal convention, whether to ignore the metallic map) from ``material.json``."""
    description = folder / "material.json"
    if not description.is_file():
        return "opengl", False
    doc = _read_json(description)
    convention = str(doc.get("normal_convention", "OpenGL")).lower()
    normal_convention = "directx" if "directx" in convention or convention.startswith("dx") else "opengl"
    notes = str(doc.get("notes", "")).lower()
    return normal_convention, "treat as dielectric" in notes


def _metal_rough_maps(
    folder: Path,
    basecolor: Path,
    normal: Path,
    normal_convention: str,
    roughness: Path | None = None,
    gloss: Path | None = None,
    metallic: Path | None = None,
    packed: Path | None = None,
) -> dict[str, np.ndarray]:
    base = _decode_file(basecolor, "diffuse", "srgb")
    normal_map = _decode_file(normal, "normal", "normal", normal_convention=normal_convention)
    packed_pixels = None
    if packed is not None:
        packed_pixels = _channels(read_pixels(packed), 3)
    if roughness is not None:
        rough = _decode_file(roughness, "roughness", "linear")
    elif gloss is not None:
        rough = 1.0 - _decode_file(gloss, "roughness", "linear")
    elif packed_pixels is not None:
        rough = np.clip(packed_pixels[..., 1:2], 0.0, 1.0)
    else:
        raise DatasetError(f"{folder}: no roughness, gloss or ORM map")
    if metallic is not None:
        metal = _decode_file(metallic, "roughness", "linear")
    elif packed_pixels is not None:
        metal = np.clip(packed_pixels[..., 2:3], 0.0, 1.0)
    else:
        metal = np.zeros_like(rough)
    _check_sizes({"basecolor": base, "normal": normal_map, "roughness": rough, "metallic": metal}, folder)
    diffuse, specular = metal_rough_to_diffuse_specular(base, metal)
    return {"diffuse": diffuse, "normal": normal_map, "roughness": rough.astype(np.float32), "specular": specular}


#: Smallest |correlation| of a normal component with its height map's slope that the green-channel
#: check acts on; below it (flat, noisy or unrelated height maps) the declared convention stands.
GREEN_CHECK_MIN_CORRELATION = 0.2


def green_contradicts_height(normal: np.ndarray, height: np.ndarray) -> bool:
    """Whether decoded normals' y component runs against their height map while x agrees.

    ``normal``: ``(H, W, 3)`` unit normals as decoded (+Y up the image); ``height``: ``(H, W)`` or
    ``(H, W, 1)``, any scale, same size. With +Y up, a normal leans along ``(-dh/dx, +dh/drow)``:
    x correlates with ``-dh/dx`` and y with ``+dh/drow`` (rows grow downwards). A height map may
    be stored inverted (both correlations negative), so only their relative sign decides: opposite
    signs, both at least :data:`GREEN_CHECK_MIN_CORRELATION` in size, mean the green channel was
    stored in the other convention than the one the normals were decoded with (a DirectX map
    labelled OpenGL, or the reverse). Anything weaker returns False.
    """
    h = np.asarray(height, dtype=np.float64)
    h = h[..., 0] if h.ndim == 3 else h
    n = np.asarray(normal, dtype=np.float64)
    if h.shape != n.shape[:2]:
        raise ValueError(f"height {h.shape} and normal {n.shape[:2]} sizes differ")
    slope_x = -(np.roll(h, -1, axis=1) - np.roll(h, 1, axis=1))
    slope_y = np.roll(h, -1, axis=0) - np.roll(h, 1, axis=0)

    def corr(a: np.ndarray, b: np.ndarray) -> float:
        a, b = a.ravel() - a.mean(), b.ravel() - b.mean()
        denom = np.sqrt((a * a).sum() * (b * b).sum())
        return float((a * b).sum() / denom) if denom > 0 else 0.0

    cx, cy = corr(n[..., 0], slope_x), corr(n[..., 1], slope_y)
    return min(abs(cx), abs(cy)) >= GREEN_CHECK_MIN_CORRELATION and cx * cy < 0


def _load_pbr(folder: Path) -> MaterialSample:
    files = _image_files(folder)
    normal_convention, dielectric = _pbr_conventions(folder)
    metallic = None if dielectric else _exact(files, "metallic")
    maps = _metal_rough_maps(
        folder,
        basecolor=_exact(files, "basecolor"),
        normal=_exact(files, "normal"),
        normal_convention=normal_convention,
        roughness=_exact(files, "roughness"),
        metallic=metallic,
    )
    height_file = _exact(files, "height")
    if height_file is not None:
        # material.json's convention comes from the source's file names, which some sources get
        # wrong (e.g. DirectX maps shipped as "normal.png"); the height map settles it.
        height = _channels(read_pixels(height_file), 1)
        if height.shape[:2] == maps["normal"].shape[:2] and green_contradicts_height(maps["normal"], height):
            maps["normal"] = maps["normal"] * np.array([1.0, -1.0, 1.0], dtype=np.float32)
    return MaterialSample(name=folder.name, maps=maps, source=str(folder), layout="pbr")


def _load_named(folder: Path, default_normal_convention: str) -> MaterialSample:
    return load_named_files(_image_files(folder), name=folder.name, normal_convention=default_normal_convention)


def load_named_files(
    files: Sequence[str | Path],
    *,
    name: str | None = None,
    normal_convention: str = "opengl",
) -> MaterialSample:
    """Load a material from map files recognised by their names (the ``named`` layout), e.g.
    ``X_diffuse.png X_normal.png X_roughness.png X_specular.png`` (capture's output) or
    ``X_Color.jpg X_NormalGL.png X_Roughness.jpg [X_Metalness.jpg]``.

    Args:
        files: the candidate files (unrecognised names are ignored).
        name: the material's name (default: the first file's folder name).
        normal_convention: of ``*_normal`` files whose name does not say GL or DX.

    Raises:
        DatasetError: a needed map is missing; ImageReadError: a file cannot be read.
    """
    files = [Path(f) for f in files]
    if not files:
        raise DatasetError("no map files given")
    folder = files[0].parent
    name = name if name is not None else folder.name
    default_normal_convention = normal_convention
    by_role: dict[str, Path] = {}
    for path in files:
        role = _role(path.stem)
        # Prefer PNG/EXR over JPEG when a map comes in several formats.
        if role is not None and (role not in by_role or path.suffix.lower() in (".png", ".exr", ".tif", ".tiff")):
            by_role[role] = path
    listed = ", ".join(p.name for p in files)
    if not by_role.keys() & {"basecolor", "diffuse"}:
        raise DatasetError(f"{folder}: no diffuse / base colour map among {listed}")
    if not by_role.keys() & {"roughness", "gloss", "packed"}:
        raise DatasetError(f"{folder}: no roughness / gloss / ORM map among {listed}")
    if "normal" in by_role:
        normal, convention = by_role["normal"], default_normal_convention
    elif "normal_dx" in by_role:
        normal, convention = by_role["normal_dx"], "directx"
    else:
        raise DatasetError(f"{folder}: no normal map among {listed}")
    if "diffuse" in by_role and "specular" in by_role:
        # Specular/gloss workflow (also capture's own output): maps are stored as the
        # conventions say (diffuse and specular sRGB-encoded in 8/16-bit files).
        # io.read_map honours the encoding / normal convention a file's metadata declares.
        maps = {
            "diffuse": np.clip(sio.read_map(by_role["diffuse"], "diffuse"), 0.0, 1.0),
            "normal": normalize_normals(sio.read_map(normal, "normal", normal_convention=convention)),
            "specular": np.clip(sio.read_map(by_role["specular"], "specular"), 0.0, 1.0),
        }
        if "roughness" in by_role:
            maps["roughness"] = np.clip(sio.read_map(by_role["roughness"], "roughness"), 0.0, 1.0)
        elif "gloss" in by_role:
            maps["roughness"] = 1.0 - np.clip(sio.read_map(by_role["gloss"], "roughness"), 0.0, 1.0)
        else:
            raise DatasetError(f"{folder}: no roughness or gloss map")
        _check_sizes(maps, folder)
        maps = {name: maps[name] for name in MAP_NAMES}
    else:
        colour = by_role.get("basecolor", by_role.get("diffuse"))
        maps = _metal_rough_maps(
            folder,
            basecolor=colour,
            normal=normal,
            normal_convention=convention,
            roughness=by_role.get("roughness"),
            gloss=by_role.get("gloss"),
            metallic=by_role.get("metallic"),
            packed=by_role.get("packed"),
        )
    return MaterialSample(name=name, maps=maps, source=str(folder), layout="named")


def load_material_folder(
    folder: str | Path,
    *,
    encoding: Mapping[str, Encoding] | None = None,
    normal_convention: str = "opengl",
) -> MaterialSample:
    """Load one material folder of any layout in :data:`LAYOUTS` (detected from file names).

    Args:
        folder: the material's folder.
        encoding: stored encodings of the authors' layout (:data:`STRIP_ENCODING` by default).
        normal_convention: of ``*_normal`` files in the named layout whose name does not say
            (``*_NormalGL`` / ``*_NormalDX`` always win).

    Raises:
        DatasetError / ImageReadError: naming the folder or file and the problem.
    """
    folder = Path(folder)
    layout = detect_layout(folder)
    if layout is None:
        raise DatasetError(
            f"{folder}: not a material folder (expected diffuse/normal/roughness/specular, "
            "basecolor/normal/roughness[/metallic], or *_Color/*_Normal*/*_Roughness files)"
        )
    if layout == "authors":
        return _load_authors(folder, dict(STRIP_ENCODING if encoding is None else encoding))
    if layout == "pbr":
        return _load_pbr(folder)
    return _load_named(folder, normal_convention)


def load_material(path: str | Path, **kwargs) -> MaterialSample:
    """Load a strip file or a material folder."""
    path = Path(path)
    if path.is_dir():
        return load_material_folder(path, **kwargs)
    if not path.exists():
        raise DatasetError(f"{path}: no such file or folder")
    return load_strip(path, encoding=kwargs.get("encoding"))


def find_materials(root: str | Path) -> list[Path]:
    """Candidate materials under ``root``: ``root`` itself if it is a strip or material folder,
    else its strip images and material sub-folders (one level), sorted by name. Next to material
    sub-folders, only images shaped like strips (4:1 or 5:1) count (a contact sheet does not).

    Raises:
        DatasetError: when ``root`` does not exist.
    """
    root = Path(root)
    if not root.exists():
        raise DatasetError(f"{root}: no such file or folder")
    if root.is_file() or detect_layout(root) is not None:
        return [root]
    folders = [c for c in sorted(root.iterdir()) if c.is_dir() and detect_layout(c) is not None]
    images = [c for c in sorted(root.iterdir())
              if c.is_file() and c.suffix.lower() in IMAGE_EXTENSIONS and not c.name.startswith(".")]
    if folders:
        # Beside material folders, loose pictures (synth's contact sheet, previews) are strips only
        # if they have a strip's shape; in a folder of strips, every image is one (or reported).
        images = [p for p in images if _has_strip_shape(p)]
    return sorted(folders + images)


def _has_strip_shape(path: Path) -> bool:
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        oiio.geterror()  # clear it: an unreadable loose file is simply not a strip
        return False
    spec = inp.spec()
    inp.close()
    return spec.height > 0 and spec.width in (4 * spec.height, 5 * spec.height)


def load_materials(
    sources: str | Path | Iterable[str | Path],
    *,
    names: Iterable[str] | None = None,
    max_size: int | None = None,
    on_skip: Callable[[str], None] | None = None,
    **kwargs,
) -> tuple[list[MaterialSample], list[str]]:
    """Load every usable material from folders / strip files, skipping the unusable ones.

    Args:
        sources: a path or paths; each is expanded by :func:`find_materials`.
        names: keep only materials with these names (strip stems / folder names); a listed
            name that is not found counts as skipped.
        max_size: box-downscale maps by an integer factor until both sides are <= this.
        on_skip: called with one message per skipped file (default: ``warnings.warn``).
        **kwargs: passed to :func:`load_material`.

    Returns:
        ``(materials, skipped messages)``.

    Raises:
        DatasetError: when nothing usable was found.
    """
    import warnings

    if isinstance(sources, (str, Path)):
        sources = [sources]
    sources = [Path(s) for s in sources]
    report = on_skip or (lambda message: warnings.warn(message, stacklevel=3))
    wanted = None if names is None else list(dict.fromkeys(names))
    materials: list[MaterialSample] = []
    skipped: list[str] = []

    def skip(message: str) -> None:
        skipped.append(message)
        report(f"skipped {message}")

    candidates: list[Path] = []
    for source in sources:
        try:
            candidates += find_materials(source)
        except DatasetError as exc:
            skip(str(exc))
    if wanted is not None:
        by_name = {}
        for path in candidates:
            by_name.setdefault(path.stem if path.is_file() else path.name, path)
        for name in wanted:
            if name not in by_name:
                skip(f"{name}: not found in {', '.join(str(s) for s in sources)}")
        candidates = [by_name[name] for name in wanted if name in by_name]
    for path in candidates:
        try:
            material = load_material(path, **kwargs)
        except SurfaceNetError as exc:
            skip(str(exc))
            continue
        if max_size is not None:
            factor = 1
            while max(material.size) // factor > max_size:
                factor *= 2
            if factor > 1:
                material = MaterialSample(
                    name=material.name,
                    maps=downscale_maps(material.maps, factor),
                    image=material.image,
                    source=material.source,
                    layout=material.layout,
                    extra_images=material.extra_images,
                )
        materials.append(material)
    if not materials:
        where = ", ".join(str(s) for s in sources) or "(no paths)"
        detail = f" ({len(skipped)} skipped)" if skipped else ""
        raise DatasetError(f"{where}: no usable material found{detail}")
    return materials, skipped
