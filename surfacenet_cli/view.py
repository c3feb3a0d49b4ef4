"""The preview page of ``surfacenet view``: one self-contained HTML file per captured material.

``surfacenet view out/photo`` writes ``out/photo.view.html``. The page inlines everything it
shows — the three.js bundle (``tools/viewer``), its own script and style
(``surfacenet_cli/viewer/``), the maps and the photos as ``data:`` URIs — so it works opened from
disk, offline, with no server: a browser loads neither ES modules nor WebGL textures from
``file://`` URLs, and a ``Content-Security-Policy`` in the page forbids every other fetch.

What is read (:func:`resolve_material`)
---------------------------------------
The target is a capture's stem (``out/photo``), its ``.gltf``, a ``capture-set`` record
(``NAME.fit.json``) or a folder holding exactly one of these. The maps come from the ``.gltf``
when there is one (it must be surfacenet's: ``asset.generator`` ``surfacenet ...``), else from
``{stem}_{map}.png``; a metal/rough material is needed (base colour, normal, and ORM or
roughness [+ metallic]). The page's map strip shows every ``{stem}_{map}.png`` /
``.jpg`` there is.

Photos and their light
----------------------
Coordinates are the material's: origin its centre, ``x`` right, ``y`` up, ``z`` towards the
camera, in **plane widths** (the plane is 1 wide and ``H / W`` high).

* A capture-set's ``NAME.fit.json`` (:func:`read_fit`): per photo its ``file`` (relative to the
  record's folder), ``camera_cm`` and ``light_cm`` (divided by ``size_cm``, the material's
  width in cm), ``exposure`` (default 1), ``excluded`` (default false) and, optionally,
  ``fov_deg`` (vertical field of view; default: the one that just covers the plane). Other keys
  are ignored. The camera looks at the origin, +y up.
* A single capture: the photo is ``--input`` or the file the maps' metadata names
  (``surfacenet:source``) in the maps' folder. Its flash is capture's estimate in the maps'
  metadata (``surfacenet:flash`` ``x=..,y=..,height=..,confidence=..``, photo pixels, see
  :mod:`surfacenet_cli.light`); when the model had no light channels (no estimate recorded) it is
  estimated from the photo now (:func:`surfacenet_cli.light.estimate_flash`); when neither
  works, it is assumed at the centre, :data:`~surfacenet_cli.light.HEIGHT_PRIOR` long sides up.
  The camera is assumed straight above the centre at the flash's height, its field of view
  just covering the plane (a phone's flash sits beside its lens). The exposure is matched to
  the photo's mean luminance (:func:`lambertian_exposure`).

The render of a photo's view lights the material with one point light of intensity
``exposure * pi * d**2`` (``d`` the light's distance from the origin): a white Lambertian
surface facing the light at the origin renders as ``exposure``.

Colour
------
The base colour is loaded as sRGB, the normal, ORM, roughness and metallic maps as non-colour
data; three.js renders in linear Rec.709 with **Khronos PBR Neutral tone mapping** (exposure 1)
and writes sRGB (:data:`TONE_MAPPING`). PBR Neutral maps a material under uniform white light of
radiance 1 back to its base colour (it subtracts the ~4 % Fresnel reflection and leaves values
below ~0.76 otherwise as they are), which is what the page's "uniform white" light shows and
what the browser test checks.

numpy, OpenImageIO and the standard library only: never imports torch.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

import numpy as np
import OpenImageIO as oiio

from . import __version__
from .colorspace import REC709_LUMA
from .errors import ImageReadError, InputError, ToolMissingError
from .io import atomic_write, read_image, read_map, read_metadata
from .json_files import read_json

__all__ = [
    "TONE_MAPPING",
    "PAGE_SUFFIX",
    "FIT_SUFFIX",
    "STRIP_MAPS",
    "BUNDLE_NAME",
    "ViewPhoto",
    "ViewMaterial",
    "parse_flash",
    "read_fit",
    "read_gltf_maps",
    "lambertian_exposure",
    "resolve_material",
    "find_three_bundle",
    "page_html",
    "page_path",
    "write_page",
]

#: How the page maps rendered radiance to the screen (three.js ``NeutralToneMapping``).
TONE_MAPPING = "Khronos PBR Neutral, exposure 1, sRGB output"
#: ``{stem}`` + this is the page's file name.
PAGE_SUFFIX = ".view.html"
#: ``{stem}`` + this is a capture-set's record.
FIT_SUFFIX = ".fit.json"
#: Maps the page's strip shows when their file exists, in this order (colour maps sRGB).
STRIP_MAPS: tuple[str, ...] = ("basecolor", "normal", "roughness", "metallic", "orm", "height",
                               "diffuse", "specular")
_COLOUR_MAPS = frozenset({"basecolor", "diffuse", "specular"})
_STRIP_EXTENSIONS = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}
#: The three.js bundle (``npm run build`` in ``tools/viewer``; a wheel carries a copy).
BUNDLE_NAME = "three.iife.js"
_ASSETS = Path(__file__).resolve().parent / "viewer"
_CHECKOUT_BUNDLE = Path(__file__).resolve().parents[1] / "tools" / "viewer" / "dist" / BUNDLE_NAME
# Photos a browser shows as they are; other formats (TIFF, EXR, ...) are converted to PNG.
_BROWSER_PHOTOS = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".webp": "image/webp"}
# Longest side of a converted photo (an EXR of 8k is not worth 100 MB of page).
_CONVERTED_MAX_SIDE = 2048


# --- value objects ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class ViewPhoto:
    """One photo of the material with the camera and light the page renders it from.

    Attributes:
        name: the photo's file name (shown in the page).
        path: the photo file, or None when it was not found (the page says so).
        width, height: the photo's size in pixels (oriented as a viewer shows it).
        camera: camera position ``(x, y, z)``, plane widths; the camera looks at the origin, +y up.
        light: point-light position ``(x, y, z)``, plane widths.
        fov_deg: the camera's vertical field of view, degrees in (0, 180).
        exposure: linear factor on the light (> 0).
        excluded: the fit left this photo out (shown, marked).
        light_source: where the light's position comes from, one line for the page.
    """

    name: str
    path: Path | None
    width: int
    height: int
    camera: tuple[float, float, float]
    light: tuple[float, float, float]
    fov_deg: float
    exposure: float = 1.0
    excluded: bool = False
    light_source: str = ""


@dataclass(frozen=True)
class ViewMaterial:
    """A captured material as the page shows it.

    Attributes:
        name: the capture's stem.
        folder: the maps' folder (the page goes there by default).
        maps: material slot -> PNG/JPEG file: ``basecolor``, ``normal`` and ``orm`` or
            ``roughness`` (and optionally ``metallic``), as the renderer uses them.
        strip: map name -> file of every map the strip shows (:data:`STRIP_MAPS`).
        width, height: the base colour map's size in pixels (the plane's aspect).
        photos: the photos beside their renders (may be empty).
        gltf: the ``.gltf`` the maps came from, or None.
        fit: the capture-set record the photos came from, or None.
        size_cm: the material's width in cm (a capture-set's), or None.
        warnings: one line each about what the page will lack (a photo not found, ...).
    """

    name: str
    folder: Path
    maps: dict[str, Path]
    strip: dict[str, Path]
    width: int
    height: int
    photos: tuple[ViewPhoto, ...] = ()
    gltf: Path | None = None
    fit: Path | None = None
    size_cm: float | None = None
    warnings: tuple[str, ...] = field(default=())


# --- reading the inputs -----------------------------------------------------------------------------


def parse_flash(text: str) -> dict[str, float] | None:
    """Capture's flash metadata (``"x=..,y=..,height=..,confidence=.."`` or ``"none"``) as a dict.

    Returns:
        ``{"x", "y", "height", "confidence": float}`` in photo pixels, or None for ``"none"``.

    Raises:
        ValueError: anything else (a missing key, a non-number, a height <= 0).
    """
    text = str(text).strip()
    if text.lower() == "none":
        return None
    values: dict[str, float] = {}
    for part in text.split(","):
        key, sep, value = part.partition("=")
        if not sep:
            raise ValueError(f"not key=value: {part!r}")
        values[key.strip()] = float(value)
    missing = [k for k in ("x", "y", "height") if k not in values]
    if missing:
        raise ValueError(f"missing {', '.join(missing)}")
    if not all(math.isfinite(v) for v in values.values()) or values["height"] <= 0:
        raise ValueError("values must be finite and the height > 0")
    values.setdefault("confidence", float("nan"))
    return values


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _vector(value: Any) -> tuple[float, float, float] | None:
    if isinstance(value, (list, tuple)) and len(value) == 3 and all(_number(v) for v in value):
        return (float(value[0]), float(value[1]), float(value[2]))
    return None


def read_fit(path: str | os.PathLike) -> tuple[float, list[dict[str, Any]]]:
    """A capture-set record ``NAME.fit.json``, checked against the minimal schema the page needs.

    Schema (other keys anywhere are ignored)::

        {"size_cm": s,                      # the material's width in cm, > 0
         "light": {"power_cm2": p},         # optional: capture-set's flash power (see below)
         "photos": [{"file": "IMG_1.jpg",   # relative to the record's folder, or absolute
                     "camera_cm": [x, y, z], "light_cm": [x, y, z],
                     "exposure": e,         # optional, > 0, default 1
                     "excluded": false,     # optional, default false
                     "fov_deg": f}, ...]}   # optional, vertical, in (0, 180)

    With ``light.power_cm2`` (capture-set's model: ``photo_linear = exposure · power_cm2 · BRDF ·
    cos θ / d_cm²``) each photo's ``exposure`` is returned in the page's convention instead (a
    white Lambertian facing the light renders as ``exposure``): ``exposure · power_cm2 / (π ·
    d_cm²)``, so that the render of a photo's view has the fitted flash's brightness.

    Returns:
        ``(size_cm, photos)``; each photo a dict with exactly the keys above (defaults filled in,
        ``fov_deg`` None when absent, ``file`` resolved to a :class:`~pathlib.Path`).

    Raises:
        InputError: not JSON, or a required key missing or of the wrong type; the message names
            the file and the key (``photos[2].camera_cm``).
    """
    path = Path(path)
    doc = read_json(path, "the capture-set record")
    if not isinstance(doc, dict):
        raise InputError(f"{path}: not a capture-set record (expected a JSON object)")
    size_cm = doc.get("size_cm")
    if not _number(size_cm) or size_cm <= 0:
        raise InputError(f"{path}: size_cm must be a positive number (the material's width in cm), got {size_cm!r}")
    photos = doc.get("photos")
    if not isinstance(photos, list) or not photos:
        raise InputError(f"{path}: photos must be a non-empty list")
    power = None
    light = doc.get("light")
    if isinstance(light, dict) and "power_cm2" in light:
        power = light["power_cm2"]
        if not _number(power) or power <= 0:
            raise InputError(f"{path}: light.power_cm2 must be a positive number, got {power!r}")
    out = []
    for k, photo in enumerate(photos):
        where = f"{path}: photos[{k}]"
        if not isinstance(photo, dict):
            raise InputError(f"{where} must be an object")
        file = photo.get("file")
        if not isinstance(file, str) or not file:
            raise InputError(f"{where}.file must be a file name")
        record: dict[str, Any] = {"file": path.parent / file}
        for key in ("camera_cm", "light_cm"):
            vec = _vector(photo.get(key))
            if vec is None:
                raise InputError(f"{where}.{key} must be three numbers [x, y, z], got {photo.get(key)!r}")
            record[key] = vec
        exposure = photo.get("exposure", 1.0)
        if not _number(exposure) or exposure <= 0:
            raise InputError(f"{where}.exposure must be a positive number, got {exposure!r}")
        excluded = photo.get("excluded", False)
        if not isinstance(excluded, bool):
            raise InputError(f"{where}.excluded must be true or false, got {excluded!r}")
        fov = photo.get("fov_deg")
        if fov is not None and (not _number(fov) or not 0 < fov < 180):
            raise InputError(f"{where}.fov_deg must be a number in (0, 180), got {fov!r}")
        if record["camera_cm"][2] <= 0:
            raise InputError(f"{where}.camera_cm must have z > 0 (in front of the material)")
        if power is not None:
            distance2 = sum(v * v for v in record["light_cm"])
            exposure = exposure * power / (math.pi * max(distance2, 1e-12))
        record.update(exposure=float(exposure), excluded=excluded, fov_deg=None if fov is None else float(fov))
        out.append(record)
    return float(size_cm), out


def _texture_file(doc: dict, gltf: Path, texture: Any, role: str) -> Path:
    try:
        image = doc["images"][doc["textures"][texture["index"]]["source"]]
        uri = image["uri"]
    except (KeyError, IndexError, TypeError):
        raise InputError(f"{gltf}: its {role} texture does not point at an image file") from None
    if not isinstance(uri, str) or urlsplit(uri).scheme:
        raise InputError(f"{gltf}: its {role} image is not a file beside it ({str(uri)[:40]!r})")
    file = gltf.parent / unquote(uri)
    if not file.is_file():
        raise InputError(f"{gltf}: its {role} map {file} is missing")
    if file.suffix.lower() not in _STRIP_EXTENSIONS:
        raise InputError(f"{gltf}: its {role} map {file} is not a PNG or JPEG file")
    return file


def read_gltf_maps(path: str | os.PathLike) -> dict[str, Path]:
    """The map files of a ``.gltf`` that ``surfacenet capture --material gltf`` wrote.

    Returns:
        ``{"basecolor", "orm", "normal": Path}``, resolved against the file's folder.

    Raises:
        InputError: not JSON, not surfacenet's (``asset.generator`` must start with
            ``surfacenet``), no metallic-roughness material, or a referenced map missing; the
            message names the file.
    """
    gltf = Path(path)
    doc = read_json(gltf, "the glTF file")
    generator = doc.get("asset", {}).get("generator") if isinstance(doc, dict) else None
    if not isinstance(doc, dict) or not isinstance(doc.get("asset"), dict):
        raise InputError(f"{gltf}: not a glTF file (no asset object)")
    if not isinstance(generator, str) or not generator.startswith("surfacenet"):
        made_by = f"written by {generator!r}" if isinstance(generator, str) else "no generator recorded"
        raise InputError(f"{gltf}: not a material file of surfacenet capture ({made_by}); "
                         "view reads what 'surfacenet capture --material gltf' writes")
    try:
        material = doc["materials"][0]
        pbr = material["pbrMetallicRoughness"]
        slots = {"basecolor": pbr["baseColorTexture"], "orm": pbr["metallicRoughnessTexture"],
                 "normal": material["normalTexture"]}
    except (KeyError, IndexError, TypeError):
        raise InputError(f"{gltf}: has no textured metallic-roughness material") from None
    roles = {"basecolor": "base colour", "orm": "ORM", "normal": "normal"}
    return {slot: _texture_file(doc, gltf, texture, roles[slot]) for slot, texture in slots.items()}


def _strip_maps(folder: Path, stem: str) -> dict[str, Path]:
    found = {}
    for name in STRIP_MAPS:
        for ext in _STRIP_EXTENSIONS:
            candidate = folder / f"{stem}_{name}{ext}"
            if candidate.is_file():
                found[name] = candidate
                break
    return found


def _maps_from_files(folder: Path, stem: str, strip: dict[str, Path], what: str) -> dict[str, Path]:
    """The renderer's maps from ``{stem}_{map}.png`` (no ``.gltf``)."""
    if "basecolor" not in strip:
        hint = " (a spec/rough capture: capture with --workflow metal-rough)" if "diffuse" in strip else ""
        raise InputError(f"{folder / (stem + '_basecolor.png')}: missing; {what} needs a base colour map{hint}")
    if "normal" not in strip:
        raise InputError(f"{folder / (stem + '_normal.png')}: missing; {what} needs a normal map")
    maps = {"basecolor": strip["basecolor"], "normal": strip["normal"]}
    if "orm" in strip:
        maps["orm"] = strip["orm"]
    elif "roughness" in strip:
        maps["roughness"] = strip["roughness"]
        if "metallic" in strip:
            maps["metallic"] = strip["metallic"]
    else:
        raise InputError(f"{folder / (stem + '_orm.png')}: missing; {what} needs an ORM or a roughness map")
    return maps


def _image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` of an image as a viewer shows it (EXIF orientation applied)."""
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        oiio.geterror()
        raise ImageReadError(f"{path}: cannot read the image")
    try:
        spec = inp.spec()
        w, h = spec.width, spec.height
        if spec.get_int_attribute("Orientation", 1) in (5, 6, 7, 8):
            w, h = h, w
        return int(w), int(h)
    finally:
        inp.close()


def _split_target(target: Path) -> tuple[Path, str]:
    """``(folder, stem)`` of a capture named by its stem, ``.gltf``, ``.fit.json`` or folder."""
    name = target.name
    if name.endswith(FIT_SUFFIX):
        if not target.is_file():
            raise InputError(f"{target}: no such file")
        return target.parent, name[: -len(FIT_SUFFIX)]
    if target.suffix.lower() == ".gltf":
        if not target.is_file():
            raise InputError(f"{target}: no such file")
        return target.parent, target.stem
    if target.is_dir():
        stems = sorted({p.name[: -len(FIT_SUFFIX)] for p in target.glob("*" + FIT_SUFFIX)}
                       | {p.stem for p in target.glob("*.gltf")}
                       | {p.name[: -len("_basecolor.png")] for p in target.glob("*_basecolor.png")})
        if not stems:
            raise InputError(f"{target}: no capture in this folder (no NAME.gltf, NAME{FIT_SUFFIX} "
                             "or NAME_basecolor.png)")
        if len(stems) > 1:
            shown = ", ".join(stems[:5]) + (", ..." if len(stems) > 5 else "")
            raise InputError(f"{target}: {len(stems)} captures in this folder ({shown}); "
                             f"name one, e.g. {target / stems[0]}")
        return target, stems[0]
    if target.is_file():
        raise InputError(f"{target}: not a capture (give its stem, e.g. out/photo, its .gltf or its {FIT_SUFFIX})")
    folder, stem = target.parent, name
    if not folder.is_dir():
        raise InputError(f"{target}: no such capture ({folder} is not a folder)")
    if not any((folder / f"{stem}{s}").is_file() for s in (".gltf", FIT_SUFFIX)) and not _strip_maps(folder, stem):
        raise InputError(f"{target}: no such capture (no {stem}.gltf or {stem}_*.png in {folder})")
    return folder, stem


def _flash_metadata(maps: dict[str, Path]) -> tuple[str | None, list[str]]:
    """The ``surfacenet:flash`` and ``surfacenet:source`` values of the maps (first that has them)."""
    source = None
    for file in maps.values():
        try:
            meta = read_metadata(file)
        except ImageReadError as exc:
            raise InputError(str(exc)) from None
        if source is None and meta.get("surfacenet:source"):
            source = str(meta["surfacenet:source"])
        if "surfacenet:flash" in meta:
            return source, [str(meta["surfacenet:flash"])]
    return source, []


def lambertian_exposure(photo: np.ndarray, albedo: np.ndarray, light: tuple[float, float, float]) -> float:
    """The exposure that gives a render of the material under ``light`` the photo's mean luminance.

    The page's light of exposure 1 has intensity ``pi * d**2`` (``d = |light|``), so a Lambertian
    point ``p`` of albedo ``a`` renders as ``a * d**2 * h / |light - p|**3`` (``h`` the light's
    height). Specular reflection and tone mapping are left out: this is an estimate for showing
    a photo and its render side by side, not a fit.

    Args:
        photo: ``(H, W, 3)`` linear RGB, the photo.
        albedo: ``(h, w, 3)`` linear base colour; covers the same area as the photo.
        light: the light's position in plane widths (see the module docstring).

    Returns:
        The exposure, clipped to ``[0.05, 20]``; 1 when the render would be black.
    """
    luma = np.asarray(REC709_LUMA, np.float64)
    h, w = albedo.shape[:2]
    # Pixel centres in plane widths: x right, y up, origin the centre.
    xs = (np.arange(w) + 0.5) / w - 0.5
    ys = ((h / 2) - (np.arange(h) + 0.5)) / w
    lx, ly, lz = light
    dist2 = (xs[None, :] - lx) ** 2 + (ys[:, None] - ly) ** 2 + lz ** 2
    falloff = (lx * lx + ly * ly + lz * lz) * lz / dist2 ** 1.5
    render = float(np.mean((albedo.astype(np.float64) @ luma) * falloff))
    target = float(np.mean(photo.astype(np.float64) @ luma))
    if not render > 1e-6 or not math.isfinite(target):
        return 1.0
    return float(np.clip(target / render, 0.05, 20.0))


def _single_photo(material_maps: dict[str, Path], folder: Path, width: int, height: int,
                  photo: Path | None) -> tuple[ViewPhoto, list[str]]:
    """The photo of a single capture with its flash, assumed camera and fitted exposure."""
    from .light import HEIGHT_PRIOR, estimate_flash

    warnings: list[str] = []
    source_name, flash_values = _flash_metadata(material_maps)
    if photo is None and source_name:
        candidate = folder / source_name
        if candidate.is_file():
            photo = candidate
        else:
            warnings.append(f"{candidate}: the photo the maps were made from is not there; "
                            "pass --input PHOTO to show it")
    elif photo is None:
        warnings.append("the maps do not name their photo; pass --input PHOTO to show it")
    image = None
    if photo is not None:
        try:
            image = read_image(photo)
        except ImageReadError as exc:
            raise InputError(str(exc)) from None
    flash, light_source = None, ""
    if flash_values:
        try:
            flash = parse_flash(flash_values[0])
            light_source = "flash: capture's estimate"
        except ValueError as exc:
            warnings.append(f"{material_maps['basecolor']}: unreadable flash metadata ({exc})")
    if flash is None and image is not None:
        found = estimate_flash(image)
        if found is not None:
            # In photo pixels; the maps have the photo's size (rescaled should they not).
            sx, sy = width / image.shape[1], height / image.shape[0]
            flash = {"x": found.x * sx, "y": found.y * sy, "height": found.height * sx,
                     "confidence": found.confidence}
            light_source = "flash: estimated from the photo by view"
    if flash is None:
        flash = {"x": width / 2, "y": height / 2, "height": HEIGHT_PRIOR[0] * max(width, height),
                 "confidence": float("nan")}
        light_source = "flash: not known; assumed over the centre"
    elif math.isfinite(flash.get("confidence", float("nan"))):
        light_source += f" (confidence {flash['confidence']:.2f})"
    # Photo pixels to plane widths (x right, y up, origin the centre).
    h = flash["height"] / width
    light = (flash["x"] / width - 0.5, (height / 2 - flash["y"]) / width, h)
    fov = math.degrees(2 * math.atan((height / width) / 2 / h))
    exposure = 1.0
    pw, ph = width, height
    if image is not None and photo is not None:
        try:
            albedo = read_map(material_maps["basecolor"], "basecolor")
            pw, ph = _image_size(photo)
        except ImageReadError as exc:
            raise InputError(str(exc)) from None
        exposure = lambertian_exposure(image, albedo, light)
        light_source += "; exposure matched to the photo's mean"
    name = photo.name if photo is not None else (source_name or "photo")
    return ViewPhoto(name=name, path=photo, width=pw, height=ph, camera=(0.0, 0.0, h), light=light,
                     fov_deg=fov, exposure=exposure, light_source=light_source), warnings


def _set_photos(fit: Path, width: int, height: int) -> tuple[float, list[ViewPhoto], list[str]]:
    size_cm, records = read_fit(fit)
    photos, warnings = [], []
    for record in records:
        file: Path = record["file"]
        camera = tuple(v / size_cm for v in record["camera_cm"])
        light = tuple(v / size_cm for v in record["light_cm"])
        path: Path | None = file
        pw, ph = width, height
        if not file.is_file():
            warnings.append(f"{fit}: photo {file} is not there; its render is shown without it")
            path = None
        else:
            try:
                pw, ph = _image_size(file)
            except ImageReadError as exc:
                warnings.append(f"{exc}; its render is shown without it")
                path = None
        fov = record["fov_deg"]
        if fov is None:
            # Just cover the plane from the camera's distance.
            distance = math.sqrt(sum(c * c for c in camera))
            half = 0.5 * max(height / width, 1.0 * ph / pw)
            fov = math.degrees(2 * math.atan(half / distance))
        photos.append(ViewPhoto(name=file.name, path=path, width=pw, height=ph, camera=camera, light=light,  # type: ignore[arg-type]
                                fov_deg=fov, exposure=record["exposure"], excluded=record["excluded"],
                                light_source=f"camera and light: {fit.name}"))
    return size_cm, photos, warnings


def resolve_material(target: str | os.PathLike, *, photo: str | os.PathLike | None = None) -> ViewMaterial:
    """Find a capture's maps and photos (see the module docstring).

    Args:
        target: a capture's stem (``out/photo``), its ``.gltf``, its ``NAME.fit.json`` or a folder
            with exactly one capture.
        photo: the photo of a single capture (default: the one its metadata names, beside the
            maps); not with a capture-set, whose photos are in its record.

    Raises:
        InputError: no capture there, several, a map missing or unreadable, a ``.gltf`` that is
            not surfacenet's, a malformed record; one line naming the file.
    """
    target = Path(target)
    folder, stem = _split_target(target)
    gltf = folder / f"{stem}.gltf"
    fit = folder / f"{stem}{FIT_SUFFIX}"
    strip = _strip_maps(folder, stem)
    what = f"surfacenet view {target}"
    if gltf.is_file():
        maps = read_gltf_maps(gltf)
        strip.update({k: v for k, v in maps.items() if k in STRIP_MAPS})
    else:
        maps = _maps_from_files(folder, stem, strip, what)
    try:
        width, height = _image_size(maps["basecolor"])
        for file in maps.values():
            size = _image_size(file)
            if size != (width, height):
                raise InputError(f"{file}: {size[0]}x{size[1]} pixels, but the base colour map is {width}x{height}")
    except ImageReadError as exc:
        raise InputError(str(exc)) from None
    warnings: list[str] = []
    size_cm = None
    if fit.is_file():
        if photo is not None:
            raise InputError(f"{fit}: a capture-set's photos come from its record; --input is for a single capture")
        size_cm, photos, warnings = _set_photos(fit, width, height)
    else:
        photo_path = None if photo is None else Path(photo)
        if photo_path is not None and not photo_path.is_file():
            raise InputError(f"{photo_path}: no such file")
        single, warnings = _single_photo(maps, folder, width, height, photo_path)
        photos = [single]
    return ViewMaterial(name=stem, folder=folder, maps=maps, strip=strip, width=width, height=height,
                        photos=tuple(photos), gltf=gltf if gltf.is_file() else None,
                        fit=fit if fit.is_file() else None, size_cm=size_cm, warnings=tuple(warnings))


# --- the page ---------------------------------------------------------------------------------------


def find_three_bundle() -> Path:
    """The three.js bundle the page inlines: the package's copy (a wheel), else the checkout's.

    Raises:
        ToolMissingError: neither exists; says how to build it.
    """
    for candidate in (_ASSETS / BUNDLE_NAME, _CHECKOUT_BUNDLE):
        if candidate.is_file():
            return candidate
    raise ToolMissingError(
        f"the viewer's three.js bundle ({BUNDLE_NAME}) is not installed: in a checkout run 'make install' "
        "(npm ci and npm run build in tools/viewer, needs Node.js); a wheel carries it when built after that")


def _data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def _file_uri(path: Path) -> str:
    mime = _STRIP_EXTENSIONS.get(path.suffix.lower())
    if mime is None:
        raise InputError(f"{path}: the page shows PNG or JPEG maps only")
    try:
        return _data_uri(path.read_bytes(), mime)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from None


def _photo_uri(path: Path) -> str:
    """A photo as a ``data:`` URI: as it is when browsers show it, else as an 8-bit sRGB PNG."""
    mime = _BROWSER_PHOTOS.get(path.suffix.lower())
    if mime is not None:
        return _data_uri(path.read_bytes(), mime)
    from .colorspace import linear_to_srgb

    image = read_image(path)
    step = max(1, math.ceil(max(image.shape[:2]) / _CONVERTED_MAX_SIDE))
    if step > 1:
        h, w = (image.shape[0] // step) * step, (image.shape[1] // step) * step
        image = image[:h, :w].reshape(h // step, step, w // step, step, 3).mean(axis=(1, 3))
    codes = np.round(linear_to_srgb(np.clip(image, 0.0, 1.0)) * 255).astype(np.uint8)
    with tempfile.TemporaryDirectory() as tmp:
        out_path = os.path.join(tmp, "photo.png")
        out = oiio.ImageOutput.create(out_path)
        spec = oiio.ImageSpec(codes.shape[1], codes.shape[0], 3, "uint8")
        if out is None or not out.open(out_path, spec) or not out.write_image(np.ascontiguousarray(codes)):
            raise ImageReadError(f"{path}: cannot convert the photo for the page ({oiio.geterror()})")
        out.close()
        return _data_uri(Path(out_path).read_bytes(), "image/png")


def _script_text(text: str) -> str:
    # Inside <script>, only "</script" (any case) ends the element; "<\/" means the same in JS/JSON.
    return text.replace("</", "<\\/")


def _config(material: ViewMaterial) -> dict[str, Any]:
    slots = {}
    for slot, file in material.maps.items():
        slots[slot] = {"file": file.name, "uri": _file_uri(file),
                       "colour": "srgb" if slot in _COLOUR_MAPS else "data"}
    strip = []
    for name, file in material.strip.items():
        uri = slots[name]["uri"] if name in slots and material.maps[name] == file else _file_uri(file)
        strip.append({"name": name, "file": file.name, "uri": uri,
                      "colour": "sRGB" if name in _COLOUR_MAPS else "non-colour data"})
    photos = []
    for p in material.photos:
        photos.append({"name": p.name, "uri": None if p.path is None else _photo_uri(p.path),
                       "width": p.width, "height": p.height, "camera": list(p.camera), "light": list(p.light),
                       "fov_deg": p.fov_deg, "exposure": p.exposure, "excluded": p.excluded,
                       "light_source": p.light_source})
    return {"name": material.name, "version": __version__, "width": material.width, "height": material.height,
            "maps": slots, "strip": strip, "photos": photos, "size_cm": material.size_cm,
            "tone_mapping": TONE_MAPPING,
            "source": (material.gltf or material.fit or material.maps["basecolor"]).name}


def page_html(material: ViewMaterial, bundle: str | os.PathLike | None = None) -> str:
    """The whole page as one HTML string (three.js, script, style, maps and photos inline).

    Args:
        material: from :func:`resolve_material`.
        bundle: the three.js bundle (default :func:`find_three_bundle`).

    Raises:
        ToolMissingError: no bundle. InputError: a map or photo cannot be read.
    """
    bundle_path = Path(bundle) if bundle is not None else find_three_bundle()
    template = (_ASSETS / "page.html").read_text(encoding="utf-8")
    parts = {
        "@@TITLE@@": html.escape(f"{material.name} — surfacenet view"),
        "@@STYLE@@": (_ASSETS / "viewer.css").read_text(encoding="utf-8"),
        "@@CONFIG@@": _script_text(json.dumps(_config(material), separators=(",", ":"))),
        "@@THREE@@": _script_text(bundle_path.read_text(encoding="utf-8")),
        "@@VIEWER@@": _script_text((_ASSETS / "viewer.js").read_text(encoding="utf-8")),
    }
    # One pass, so that nothing inserted is searched for the next marker.
    out, rest = [], template
    while True:
        positions = [(rest.find(m), m) for m in parts if rest.find(m) >= 0]
        if not positions:
            out.append(rest)
            break
        pos, marker = min(positions)
        out.append(rest[:pos])
        out.append(parts[marker])
        rest = rest[pos + len(marker):]
    return "".join(out)


def page_path(material: ViewMaterial) -> Path:
    """Where the page goes by default: ``{folder}/{stem}.view.html``."""
    return material.folder / f"{material.name}{PAGE_SUFFIX}"


def write_page(material: ViewMaterial, output: str | os.PathLike | None = None, *,
               bundle: str | os.PathLike | None = None) -> Path:
    """Write the page atomically (:func:`surfacenet_cli.io.atomic_write`); returns its path.

    Raises:
        ToolMissingError, InputError: as :func:`page_html`. ImageWriteError: cannot write.
    """
    target = Path(output) if output is not None else page_path(material)
    text = page_html(material, bundle)
    data = text.encode("utf-8")

    def write(temp: str) -> None:
        with open(temp, "wb") as f:
            f.write(data)

    atomic_write(target, write)
    return target

