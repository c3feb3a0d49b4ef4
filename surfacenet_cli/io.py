"""Image I/O of the capture path (OpenImageIO + numpy): read photos, write and read maps.

Reading photos (:func:`read_image`)
-----------------------------------
Any format OpenImageIO reads (JPEG, PNG 8/16, TIFF, EXR, HDR, WebP, ...; see
:func:`list_readable_extensions`). The result is always ``(H, W, 3)`` float32 linear sRGB:

* EXIF orientation is applied (the array is what a viewer shows);
* alpha is dropped; grey (with or without alpha) becomes RGB; CMYK JPEGs come out as RGB
  (libjpeg's Adobe-inverted CMYK, converted by OIIO with ``R = (1 - C)(1 - K)`` etc.: there is no
  colour management engine here, so a CMYK ICC profile is not applied);
* 8/16-bit files are sRGB-encoded unless the file states another colour space, in this order:
  ICC profile (identified by its colorants, see :func:`~surfacenet_cli.colorspace.colourspace_from_icc`),
  ``Exif:ColorSpace == 2`` (Adobe RGB, as some cameras write it), the file's colour-space
  attribute (``oiio:ColorSpace``, e.g. a PNG ``gAMA`` of 1.0 means linear). An unrecognised ICC
  profile is treated as sRGB. Display P3, Adobe RGB (1998), ProPhoto RGB and BT.2020 files are
  converted to linear sRGB; wide-gamut colours then fall outside [0, 1] and are kept;
* float files (EXR, HDR, float TIFF) are linear sRGB; NaN or infinite values are an error (a photo
  with them is damaged; silently replacing them would hide it).

Before any pixel is decoded the header is checked against ``max_pixels`` (a decompression-bomb
guard, default :data:`DEFAULT_MAX_PIXELS`, overridable by the environment variable
:data:`MAX_PIXELS_ENV`) and against :data:`MIN_SIDE`. Every failure raises
:class:`~surfacenet_cli.errors.ImageReadError` whose message names the file and the problem.

Writing maps (:func:`write_map`)
--------------------------------
One map per file, encoded as :mod:`surfacenet_cli.conventions` specifies, in one of the
:data:`FORMATS`. Files are written atomically: a hidden temporary file in the target folder,
fsync, then ``os.replace``; a reader never sees a partial file and a failure leaves any existing
file untouched. :func:`read_map` inverts :func:`write_map`.

Leftovers of a killed run (:func:`remove_stale_partials`)
---------------------------------------------------------
A process killed mid-write (SIGKILL, power loss) cannot remove its temporary files. Their names
(:func:`temp_path`) say who wrote them: ``.{name}.{kind}-{host}-{pid}-{random}{ext}`` with
``kind`` ``tmp`` (:func:`atomic_write`) or ``partial`` (a map of ``surfacenet capture`` waiting
for the photo's other maps), ``host`` 8 hex digits of a hash of the machine's host name and
``pid`` the writing process. :func:`remove_stale_partials` removes from one folder exactly the
files of that pattern (extension ``png``, ``tif``, ``tiff``, ``exr`` or ``json``) whose writer is
gone: on this host, when no process ``pid`` runs (a zombie counts as gone); written from another
host (a shared folder), or named by an older version without host and pid, when the file has not
been modified for :data:`STALE_PARTIAL_AGE_S`. A file of a live process is never removed.

numpy only: this module never imports torch.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import OpenImageIO as oiio

from . import __version__
from .colorspace import (
    codes_to_linear_srgb,
    colourspace_from_icc,
    colourspace_from_name,
    linear_to_srgb,
    srgb_to_linear,
)
from .conventions import DEFAULT_NORMAL_CONVENTION, NORMAL_CONVENTIONS, map_spec
from .errors import ImageReadError, ImageWriteError, InputError

__all__ = [
    "DEFAULT_MAX_PIXELS",
    "MAX_PIXELS_ENV",
    "MIN_SIDE",
    "FileFormat",
    "FORMATS",
    "get_format",
    "list_readable_extensions",
    "is_readable_image",
    "max_pixels_limit",
    "read_image",
    "read_pixels",
    "read_metadata",
    "encode_map",
    "decode_map",
    "write_map",
    "atomic_write",
    "temp_path",
    "STALE_PARTIAL_AGE_S",
    "remove_stale_partials",
    "read_map",
]

#: Largest photo :func:`read_image` decodes by default (width * height).
DEFAULT_MAX_PIXELS = 16384 * 16384
#: Environment variable overriding :data:`DEFAULT_MAX_PIXELS` (a positive integer).
MAX_PIXELS_ENV = "SURFACENET_MAX_PIXELS"
#: Smallest accepted side of a photo, in pixels.
MIN_SIDE = 16

_FLOAT_TYPES = (oiio.BASETYPE.HALF, oiio.BASETYPE.FLOAT, oiio.BASETYPE.DOUBLE)
# What OIIO lists but a folder scan should not pick up: pseudo-formats (null, term), depth
# buffers (zfile), and ".z", which is far more often a compressed file than an IFF image.
_NOT_IMAGE_FORMATS = {"null", "term", "zfile"}
_NOT_IMAGE_EXTENSIONS = {"z"}
#: Extensions read through pillow-heif (an iPhone's photos are HEIC); OpenImageIO's wheels lack libheif.
HEIF_EXTENSIONS = ("avif", "heic", "heif", "hif")


# --- formats ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FileFormat:
    """One output format of :func:`write_map`.

    Attributes:
        name: the registry key (``--format`` value).
        extension: file extension written, without the dot.
        writer: OpenImageIO format name of the writer.
        pixel_type: OIIO pixel type: ``uint8``, ``uint16`` (integer files: encoded values),
            ``half`` or ``float`` (float files: linear values, raw normals).
        compression: OIIO ``compression`` attribute, or None for the writer's default.
        custom_metadata: whether the format keeps arbitrary ``surfacenet:*`` attributes; if not
            (TIFF), they are stored as JSON in ``ImageDescription``.
        description: one line for help texts.
    """

    name: str
    extension: str
    writer: str
    pixel_type: str
    compression: str | None
    custom_metadata: bool
    description: str

    @property
    def integer(self) -> bool:
        return self.pixel_type in ("uint8", "uint16")

    @property
    def max_code(self) -> int:
        """Largest integer code (255 or 65535); only for integer formats."""
        return {"uint8": 255, "uint16": 65535}[self.pixel_type]


FORMATS: dict[str, FileFormat] = {
    f.name: f
    for f in (
        FileFormat("png", "png", "png", "uint8", None, True, "8-bit PNG"),
        FileFormat("png16", "png", "png", "uint16", None, True, "16-bit PNG"),
        FileFormat("tiff", "tif", "tiff", "uint16", "zip", False, "16-bit TIFF, zip compression"),
        FileFormat("exr", "exr", "openexr", "half", "zip", True, "OpenEXR, half float, zip compression"),
        FileFormat("exr32", "exr", "openexr", "float", "zip", True, "OpenEXR, 32-bit float, zip compression"),
    )
}

# Extensions each writer accepts for a target path (the format's own first).
_WRITER_EXTENSIONS = {"png": ("png",), "tiff": ("tif", "tiff"), "openexr": ("exr",)}


def get_format(name: str) -> FileFormat:
    """The :data:`FORMATS` entry ``name``; raises ``ValueError`` listing the valid names."""
    try:
        return FORMATS[name]
    except KeyError:
        raise ValueError(f"unknown format {name!r}; valid formats: {', '.join(FORMATS)}") from None


def list_readable_extensions() -> tuple[str, ...]:
    """Lower-case file extensions (no dot) of the image formats this OpenImageIO build reads, plus
    HEIC/HEIF/AVIF (read through pillow-heif, :data:`HEIF_EXTENSIONS`).

    A file with another extension may still be readable (OIIO also tries every reader on the
    content); this list is what a folder scan looks for.
    """
    exts = set(HEIF_EXTENSIONS)
    for entry in oiio.get_string_attribute("extension_list").split(";"):
        fmt, _, names = entry.partition(":")
        if fmt in _NOT_IMAGE_FORMATS:
            continue
        exts.update(e.lower() for e in names.split(",") if e)
    return tuple(sorted(exts - _NOT_IMAGE_EXTENSIONS))


def is_readable_image(path: str | os.PathLike) -> bool:
    """Whether ``path`` has the extension of a readable image format (the file is not opened)."""
    ext = os.path.splitext(os.fspath(path))[1].lstrip(".").lower()
    return ext in _readable_extension_set()


_READABLE: frozenset[str] | None = None


def _readable_extension_set() -> frozenset[str]:
    global _READABLE
    if _READABLE is None:
        _READABLE = frozenset(list_readable_extensions())
    return _READABLE


# --- reading ----------------------------------------------------------------------------------------


def max_pixels_limit(max_pixels: int | None = None) -> int:
    """The pixel limit in force: ``max_pixels`` if given, else ``$SURFACENET_MAX_PIXELS``, else default.

    Raises :class:`InputError` if the environment variable is not a positive integer.
    """
    if max_pixels is not None:
        return int(max_pixels)
    raw = os.environ.get(MAX_PIXELS_ENV)
    if raw is None or raw.strip() == "":
        return DEFAULT_MAX_PIXELS
    try:
        value = int(raw.replace("_", ""))
    except ValueError:
        value = 0
    if value <= 0:
        raise InputError(f"{MAX_PIXELS_ENV}={raw!r} is not a positive integer")
    return value


def _one_line(text: str) -> str:
    return "; ".join(line.strip() for line in text.splitlines() if line.strip()) or "unknown error"


_OIIO_SIZE_LIMIT = re.compile(r"exceeds the .*limit.*claimed to be (\d+)x(\d+)", re.S)


def _check_file(path: str) -> None:
    if not os.path.exists(path):
        raise ImageReadError(f"{path}: no such file")
    if os.path.isdir(path):
        raise ImageReadError(f"{path}: is a folder, not an image file")
    if os.path.getsize(path) == 0:
        raise ImageReadError(f"{path}: empty file (0 bytes)")


_STDERR_LOCK = threading.Lock()


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _is_png(path: str) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(8) == _PNG_SIGNATURE
    except OSError:
        return False


@contextmanager
def _native_stderr_silenced(active: bool = True) -> Iterator[None]:
    """Send file descriptor 2 to /dev/null while libpng runs (when ``active``).

    libpng prints "libpng error: ..." on the process's stderr before OIIO reports the same
    problem through ``geterror()``; that would be a second, raw line next to the one-line
    message the user gets. The other codecs report through OIIO only. Writes of other threads
    to stderr meanwhile are lost too, hence only around PNG decoding calls.
    """
    if not active:
        yield
        return
    with _STDERR_LOCK:
        saved = None
        try:
            if sys.stderr is not None:
                sys.stderr.flush()
            saved = os.dup(2)
        except (OSError, ValueError):
            pass
        if saved is None:  # no stderr to protect
            yield
            return
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 2)
            os.close(devnull)
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def _open(path: str, limit: int | None = None) -> oiio.ImageInput:
    """Open ``path`` (header only); ``limit``: the pixel limit in force, for messages."""
    _check_file(path)
    oiio.geterror()  # drop any stale global error so the message below is about this file
    # Straight (unassociated) colour as stored: by default OIIO premultiplies PNG/WebP/TIFF colour
    # by alpha, which would darken the photo where alpha < 1 once alpha is dropped.
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    with _native_stderr_silenced(_is_png(path)):
        inp = oiio.ImageInput.open(path, config)
    if inp is None:
        reason = oiio.geterror()
        claimed = _OIIO_SIZE_LIMIT.search(reason)
        if claimed:  # OIIO's own guard (limits:imagesize_MB) fired on the header
            w, h = claimed.groups()
            if limit is not None and int(w) * int(h) > limit:
                raise ImageReadError(f"{path}: {w}x{h} pixels is over the limit of {limit} pixels")
            raise ImageReadError(f"{path}: {w}x{h} pixels is over the decoder's memory limit")
        if "could not find a format reader" in reason:
            ext = os.path.splitext(path)[1] or "(no extension)"
            raise ImageReadError(f"{path}: unsupported image format {ext}; convert it to JPEG, PNG, TIFF or EXR")
        if not os.access(path, os.R_OK):
            raise ImageReadError(f"{path}: permission denied")
        raise ImageReadError(f"{path}: not a readable image ({_one_line(reason)})")
    return inp


def _read_channels(inp: oiio.ImageInput, path: str, chbegin: int, chend: int,
                   pixel_type: str = "float") -> np.ndarray:
    """Decode channels [chbegin, chend) of subimage 0 as (H, W, C) ``pixel_type``.

    ``float``: integer files normalised to [0, 1]; ``uint8`` / ``uint16``: integer codes (OIIO
    rescales other bit depths to the requested one).
    """
    with _native_stderr_silenced(inp.format_name() == "png"):
        data = inp.read_image(0, 0, chbegin, chend, pixel_type)
    # OIIO hands back what it decoded of a truncated JPEG and only flags the error.
    if data is None or inp.has_error:
        raise ImageReadError(f"{path}: corrupt or truncated image ({_one_line(inp.geterror())})")
    data = np.asarray(data)
    if data.ndim == 2:
        data = data[:, :, None]
    return data


def _colour_channels(spec: oiio.ImageSpec) -> list[int]:
    """Indices of the R, G, B channels (grey: the grey channel three times)."""
    names = [n.upper() for n in spec.channelnames]
    if all(c in names for c in "RGB"):
        return [names.index(c) for c in "RGB"]
    colour = [i for i in range(spec.nchannels) if i != spec.alpha_channel]
    if len(colour) >= 3:
        return colour[:3]
    return [colour[0] if colour else 0] * 3


def _source_colourspace(spec: oiio.ImageSpec) -> str:
    """Registry name of the colour space an integer file's pixels are encoded in."""
    icc = spec.getattribute("ICCProfile")
    if icc is not None:
        found = colourspace_from_icc(bytes(np.asarray(icc, dtype=np.uint8)))
        if found is not None:
            return found
    if spec.get_int_attribute("Exif:ColorSpace", 1) == 2:
        return "Adobe RGB (1998)"
    named = spec.get_string_attribute("oiio:ColorSpace", "")
    return (colourspace_from_name(named) if named else None) or "sRGB"


def _orient(a: np.ndarray, orientation: int) -> np.ndarray:
    """Apply EXIF orientation ``orientation`` (1-8) to an (H, W, C) array: stored -> displayed."""
    if orientation == 2:
        return a[:, ::-1]
    if orientation == 3:
        return a[::-1, ::-1]
    if orientation == 4:
        return a[::-1]
    if orientation == 5:
        return a.transpose(1, 0, 2)
    if orientation == 6:
        return np.rot90(a, -1)
    if orientation == 7:
        return a[::-1, ::-1].transpose(1, 0, 2)
    if orientation == 8:
        return np.rot90(a, 1)
    return a


def read_image(path: str | os.PathLike, *, max_pixels: int | None = None) -> np.ndarray:
    """Read a photo as linear sRGB.

    Args:
        path: any image file OpenImageIO reads.
        max_pixels: largest accepted width * height, checked on the header before decoding;
            None: ``$SURFACENET_MAX_PIXELS`` or :data:`DEFAULT_MAX_PIXELS`.

    Returns:
        ``(H, W, 3)`` float32, C-contiguous, linear sRGB, in display orientation. Integer files
        give [0, 1] for sRGB sources; wide-gamut sources and float files may leave [0, 1].

    Raises:
        ImageReadError: missing, empty, unreadable, unsupported, truncated or corrupt file;
            side below :data:`MIN_SIDE`; more than ``max_pixels`` pixels; NaN or infinite values.
            The message names the file and the problem.
        InputError: ``$SURFACENET_MAX_PIXELS`` is malformed.
    """
    p = os.fspath(path)
    limit = max_pixels_limit(max_pixels)
    if _is_heif(p):
        return _read_heif(p, limit)
    inp = _open(p, limit)
    try:
        spec = inp.spec()
        w, h = spec.width, spec.height
        if spec.depth > 1:
            raise ImageReadError(f"{p}: volume images ({w}x{h}x{spec.depth}) are not supported")
        if w * h > limit:
            raise ImageReadError(
                f"{p}: {w}x{h} pixels is over the limit of {limit} pixels (raise it with --max-pixels or {MAX_PIXELS_ENV})"
            )
        if min(w, h) < MIN_SIDE:
            raise ImageReadError(f"{p}: {w}x{h} pixels is too small; the minimum side is {MIN_SIDE} px")
        channels = _colour_channels(spec)
        lo, hi = min(channels), max(channels) + 1
        is_float = spec.format.basetype in _FLOAT_TYPES
        # Integer files stay integer codes until a lookup table decodes them (exact and fast).
        pixel_type = "float" if is_float else ("uint8" if spec.format.basetype == oiio.BASETYPE.UINT8 else "uint16")
        data = _read_channels(inp, p, lo, hi, pixel_type)
        source = "linear sRGB" if is_float else _source_colourspace(spec)
        orientation = spec.get_int_attribute("Orientation", 1)
    finally:
        inp.close()

    picked = [c - lo for c in channels]
    rgb = data if picked == list(range(data.shape[2])) else data[:, :, picked]
    rgb = _orient(rgb, orientation)
    if not is_float:
        return codes_to_linear_srgb(rgb, source)
    bad = int(np.count_nonzero(~np.isfinite(rgb)))
    if bad:
        raise ImageReadError(f"{p}: contains {bad} NaN or infinite values")
    return np.ascontiguousarray(rgb, dtype=np.float32)


def _is_heif(path: str) -> bool:
    """A HEIF-family file: by extension, or by its ``ftyp`` box (a renamed iPhone photo)."""
    if os.path.splitext(path)[1].lstrip(".").lower() in HEIF_EXTENSIONS:
        return True
    try:
        with open(path, "rb") as f:
            head = f.read(12)
    except OSError:
        return False
    return head[4:8] == b"ftyp" and head[8:12] in (b"heic", b"heix", b"hevc", b"heim", b"heis", b"mif1", b"msf1",
                                                   b"avif", b"avis")


def _heif_image(path: str):
    """The file opened by Pillow with pillow-heif's opener, or a one-line error naming what to install."""
    _check_file(path)
    try:
        import pillow_heif
        from PIL import Image
    except ImportError:
        raise ImageReadError(f"{path}: reading HEIC/HEIF photos needs pillow-heif: pip install pillow-heif") from None
    pillow_heif.register_heif_opener()
    try:
        return Image.open(path)
    except (OSError, ValueError, SyntaxError) as exc:
        raise ImageReadError(f"{path}: not a readable HEIF image ({_one_line(str(exc))})") from None


def _read_heif(path: str, limit: int) -> np.ndarray:
    """:func:`read_image` for HEIC/HEIF/AVIF: 8-bit codes in the file's ICC colour space (Display P3 on an
    iPhone), EXIF orientation applied."""
    from PIL import ImageOps

    image = _heif_image(path)
    with image:
        w, h = image.size
        if w * h > limit:
            raise ImageReadError(
                f"{path}: {w}x{h} pixels is over the limit of {limit} pixels (raise it with --max-pixels or {MAX_PIXELS_ENV})"
            )
        if min(w, h) < MIN_SIDE:
            raise ImageReadError(f"{path}: {w}x{h} pixels is too small; the minimum side is {MIN_SIDE} px")
        icc = image.info.get("icc_profile")
        try:
            shown = ImageOps.exif_transpose(image)
            codes = np.asarray(shown.convert("RGB"))
        except (OSError, ValueError, SyntaxError) as exc:
            raise ImageReadError(f"{path}: corrupt or truncated image ({_one_line(str(exc))})") from None
    source = (colourspace_from_icc(bytes(icc)) if icc else None) or "sRGB"
    return codes_to_linear_srgb(codes, source)


def read_focal_length_35mm(path: str | os.PathLike) -> float | None:
    """The photo's EXIF 35 mm-equivalent focal length (``FocalLengthIn35mmFilm``) in mm, or ``None``."""
    p = os.fspath(path)
    if _is_heif(p):
        image = _heif_image(p)
        with image:
            value = image.getexif().get_ifd(0x8769).get(0xA405)
        return float(value) if value else None
    inp = _open(p)
    try:
        value = inp.spec().get_float_attribute("Exif:FocalLengthIn35mmFilm", 0.0)
    finally:
        inp.close()
    return float(value) if value > 0 else None


def read_pixels(path: str | os.PathLike) -> np.ndarray:
    """The stored pixel values of any image, undecoded: ``(H, W, C)`` float32, all channels.

    Integer files are normalised to [0, 1] (code / max code); no colour decoding, no orientation.
    For data files (ground-truth maps, strips) whose encoding the caller knows.

    Raises:
        ImageReadError: as :func:`read_image` (no size limits).
    """
    p = os.fspath(path)
    inp = _open(p)
    try:
        return _read_channels(inp, p, 0, inp.spec().nchannels).astype(np.float32, copy=False)
    finally:
        inp.close()


def _metadata_from_spec(spec: oiio.ImageSpec) -> dict[str, Any]:
    meta: dict[str, Any] = {}
    description = spec.get_string_attribute("ImageDescription", "")
    if description.startswith("{"):
        try:
            stored = json.loads(description)
        except ValueError:
            stored = None
        if isinstance(stored, dict) and isinstance(stored.get("surfacenet"), dict):
            meta.update(stored["surfacenet"])
    for attr in spec.extra_attribs:
        if attr.name.startswith("surfacenet:") or attr.name == "Software":
            meta[attr.name] = attr.value
    return meta


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """``Software`` and every ``surfacenet:*`` attribute of a file (from TIFF's JSON description too)."""
    p = os.fspath(path)
    inp = _open(p)
    try:
        return _metadata_from_spec(inp.spec())
    finally:
        inp.close()


# --- map encodings ----------------------------------------------------------------------------------


def _check_convention(normal_convention: str) -> None:
    if normal_convention not in NORMAL_CONVENTIONS:
        raise ValueError(
            f"unknown normal convention {normal_convention!r}; valid: {', '.join(NORMAL_CONVENTIONS)}"
        )


def _as_map_array(map_name: str, values: np.ndarray) -> np.ndarray:
    spec = map_spec(map_name)
    # A C-ordered copy: encoding works in place, and OIIO refuses arrays whose channels are not
    # contiguous (a channels-last view of a (C, H, W) model output, for instance).
    a = np.array(values, dtype=np.float32, order="C")
    if a.ndim == 2 and spec.channels == 1:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] != spec.channels:
        raise ValueError(f"{map_name} map must be (H, W, {spec.channels}), got shape {np.shape(values)}")
    return a


def encode_map(map_name: str, values: np.ndarray, *, integer: bool,
               normal_convention: str = DEFAULT_NORMAL_CONVENTION) -> tuple[np.ndarray, str]:
    """In-memory map values -> file values and the name of their encoding.

    Args:
        map_name: one of ``conventions.OUTPUT_MAP_NAMES``.
        values: ``(H, W, C)`` float32 in the in-memory convention (roughness may be ``(H, W)``).
        integer: encode for an 8/16-bit file (values in [0, 1], clipped) or for a float file.
        normal_convention: ``directx`` flips the normal's Y.

    Returns:
        ``(H, W, C)`` float32 file values and the encoding (``srgb``, ``linear``, ``normal`` =
        (n + 1) / 2, or ``normal_xyz`` = raw XYZ).
    """
    _check_convention(normal_convention)
    spec = map_spec(map_name)
    a = _as_map_array(map_name, values)
    if map_name == "normal" and normal_convention == "directx":
        a[:, :, 1] *= -1
    if not integer:
        return a, spec.float_encoding
    encoding = spec.integer_encoding
    if encoding == "srgb":
        a = linear_to_srgb(np.clip(a, 0.0, 1.0))
    elif encoding == "normal":
        a = (a + 1.0) * 0.5
    return np.clip(a, 0.0, 1.0), encoding


def decode_map(map_name: str, stored: np.ndarray, encoding: str,
               normal_convention: str = DEFAULT_NORMAL_CONVENTION) -> np.ndarray:
    """File values (integer files normalised to [0, 1]) -> in-memory map values; inverse of :func:`encode_map`.

    ``stored`` is ``(H, W, K)``; the map's channels are taken from it (a 1-channel file gives a
    3-channel map by repetition, extra channels such as alpha are dropped).

    Returns:
        ``(H, W, C)`` float32 in the in-memory convention.
    """
    _check_convention(normal_convention)
    spec = map_spec(map_name)
    a = np.asarray(stored, dtype=np.float32)
    if a.ndim == 2:
        a = a[:, :, None]
    a = np.repeat(a[:, :, :1], spec.channels, axis=2) if a.shape[2] < spec.channels else a[:, :, :spec.channels]
    a = np.array(a, dtype=np.float32)
    if encoding == "srgb":
        a = srgb_to_linear(a)
    elif encoding == "normal":
        a = a * 2.0 - 1.0
    elif encoding not in ("linear", "normal_xyz"):
        raise ValueError(f"unknown map encoding {encoding!r}; valid: srgb, linear, normal, normal_xyz")
    if map_name == "normal" and normal_convention == "directx":
        a[:, :, 1] *= -1
    return a


# --- writing ----------------------------------------------------------------------------------------


def _attribute_name(key: str) -> str:
    # Namespaced (``x:y``) and standard capitalised names (``Copyright``) pass as they are;
    # plain keys such as ``model`` become ``surfacenet:model``.
    return key if ":" in key or key[:1].isupper() else f"surfacenet:{key}"


def _attribute_value(value: Any) -> str:
    # Strings only: PNG keeps nothing else (its text chunks), and one type for every format
    # means readers never need to know which file they are looking at.
    if isinstance(value, str):
        return value
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, int | float):
        return repr(value)
    return json.dumps(value, sort_keys=True, default=str)


def _map_attributes(map_name: str, encoding: str, normal_convention: str,
                    metadata: Mapping[str, Any] | None) -> dict[str, str]:
    attrs: dict[str, str] = {
        "Software": f"surfacenet {__version__}",
        "surfacenet:map": map_name,
        "surfacenet:encoding": encoding,
        "surfacenet:normal_convention": normal_convention,
    }
    for key, value in (metadata or {}).items():
        attrs[_attribute_name(str(key))] = _attribute_value(value)
    return attrs


def _colour_space_name(map_name: str, encoding: str) -> str:
    """OIIO colour-space name of a map file (PNG: sRGB chunk or none; EXR: colorInteropID)."""
    if map_spec(map_name).integer_encoding != "srgb":
        # Normals, roughness, metallic, ORM and height are not colours. Labelling them "linear"
        # would make the PNG writer add a gAMA 1.0 chunk, which browsers and some engines apply
        # to texture data.
        return "data"
    return "srgb_rec709_scene" if encoding == "srgb" else "lin_rec709_scene"


def _write_pixels(filename: str, pixels: np.ndarray, spec: oiio.ImageSpec, writer: str) -> None:
    """Write ``pixels`` to ``filename`` with OIIO writer ``writer``; raise OSError on failure."""
    out = oiio.ImageOutput.create(writer)
    if out is None:
        raise OSError(_one_line(oiio.geterror()))
    if not out.open(filename, spec):
        raise OSError(_one_line(out.geterror()))
    ok = out.write_image(pixels)
    error = out.geterror()
    ok = out.close() and ok
    if not ok:
        raise OSError(_one_line(error or out.geterror()))


def _fsync(path: str, directory: bool = False) -> None:
    fd = os.open(path, os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _check_target(path: str, fmt: FileFormat) -> str:
    """The target's folder, after checking the target can be written; raises ImageWriteError."""
    ext = os.path.splitext(path)[1].lstrip(".").lower()
    if ext not in _WRITER_EXTENSIONS[fmt.writer]:
        raise ImageWriteError(
            f"{path}: format {fmt.name} writes .{fmt.extension} files, not {('.' + ext) if ext else 'no extension'}"
        )
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.exists(folder):
        raise ImageWriteError(f"{path}: output folder {folder} does not exist")
    if not os.path.isdir(folder):
        raise ImageWriteError(f"{path}: {folder} is not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ImageWriteError(f"{path}: output folder {folder} is not writable")
    if os.path.isdir(path):
        raise ImageWriteError(f"{path}: a folder of that name exists")
    return folder


#: Rows encoded at a time by :func:`_encode_pixels`: the float temporaries of the encoding stay
#: band-sized, so writing an 8192² map needs little more than its file-typed pixels.
_ENCODE_BAND_ROWS = 256


def _map_format(map_name: str, file_format: FileFormat) -> FileFormat:
    """The format a map is really written in: ``high_precision`` maps (height) get 16 bits in
    integer files and float32 in EXR, whatever the format's own depth."""
    if not map_spec(map_name).high_precision:
        return file_format
    if file_format.integer and file_format.pixel_type != "uint16":
        return replace(file_format, pixel_type="uint16", description=f"{file_format.description}, 16-bit for this map")
    if not file_format.integer and file_format.pixel_type != "float":
        return replace(file_format, pixel_type="float", description=f"{file_format.description}, float for this map")
    return file_format


def _encode_pixels(target: str, map_name: str, values: np.ndarray, file_format: FileFormat,
                   normal_convention: str) -> tuple[np.ndarray, str]:
    """File pixels ``(H, W, C)`` (uint8/uint16 codes or float32) of one map, encoded band by band."""
    spec = map_spec(map_name)
    src = np.asarray(values)
    if src.ndim == 2 and spec.channels == 1:
        src = src[:, :, None]
    if src.ndim != 3 or src.shape[2] != spec.channels:
        raise ValueError(f"{map_name} map must be (H, W, {spec.channels}), got shape {np.shape(values)}")
    dtype = file_format.pixel_type if file_format.integer else "float32"
    pixels = np.empty(src.shape, dtype=dtype)
    encoding = spec.integer_encoding if file_format.integer else spec.float_encoding
    for top in range(0, src.shape[0], _ENCODE_BAND_ROWS):
        band = slice(top, top + _ENCODE_BAND_ROWS)
        file_values, encoding = encode_map(map_name, src[band], integer=file_format.integer,
                                           normal_convention=normal_convention)
        bad = int(np.count_nonzero(~np.isfinite(file_values)))
        if bad:
            raise ImageWriteError(f"{target}: {map_name} map has NaN or infinite values; not written")
        if file_format.integer:
            pixels[band] = np.rint(file_values * file_format.max_code)
        else:
            pixels[band] = file_values
    return pixels, encoding


#: A temporary file written from another host (or by an older version, whose names carry no
#: host and pid) is stale once unmodified for this long. A writer touches its file continuously
#: and renames it within minutes even for the largest maps, so an hour only errs on the side of
#: keeping files.
STALE_PARTIAL_AGE_S = 3600.0

_TEMP_KINDS = ("tmp", "partial")
_TEMP_EXTENSIONS = ("png", "tif", "tiff", "exr", "json")
# ``base`` may itself be a temporary name: a capture map is written through atomic_write onto
# its ``partial`` name, so a kill at that moment leaves ``..x_normal.png.partial-….png.tmp-….png``.
_TEMP_NAME = re.compile(
    r"\.(?P<base>.+)\.(?:" + "|".join(_TEMP_KINDS) + r")-"
    r"(?:(?P<host>[0-9a-f]{8})-(?P<pid>[1-9][0-9]{0,9})-)?[0-9a-f]{8}"
    r"\.(?:" + "|".join(_TEMP_EXTENSIONS) + r")"
)


def _host_tag() -> str:
    # A hash, not the name itself: host names may hold characters that do not belong in file names.
    return hashlib.sha256(socket.gethostname().encode("utf-8", "surrogateescape")).hexdigest()[:8]


def temp_path(target: str | os.PathLike, kind: str = "tmp") -> str:
    """A fresh hidden temporary name beside ``target``: ``.{name}.{kind}-{host}-{pid}-{random}{ext}``.

    Same folder (so ``os.replace`` onto ``target`` is atomic), same extension (so writers that
    guess the format from the name pick the right one), and the writer's host and pid, so that
    :func:`remove_stale_partials` can tell a killed run's leftovers from a live run's files.
    ``kind``: ``tmp`` or ``partial``.
    """
    if kind not in _TEMP_KINDS:
        raise ValueError(f"unknown temporary kind {kind!r}; valid: {', '.join(_TEMP_KINDS)}")
    target = os.fspath(target)
    folder, name = os.path.split(target)
    tag = f"{_host_tag()}-{os.getpid()}-{secrets.token_hex(4)}"
    return os.path.join(folder, f".{name}.{kind}-{tag}{os.path.splitext(name)[1]}")


def _pid_running(pid: int) -> bool:
    """Whether process ``pid`` of this host exists and is not a zombie (POSIX; elsewhere: assume yes)."""
    if pid == os.getpid():
        return True
    if os.name != "posix":
        return True  # os.kill(pid, 0) would terminate the process on Windows
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # it exists, run by another user
    except (OverflowError, OSError):
        return False  # not a valid pid of this system
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            state = f.read().rsplit(b")", 1)[1].split()[0]
    except (OSError, IndexError):
        return True
    # Killed but not yet reaped by its parent: it runs no more code and writes nothing.
    return state not in (b"Z", b"X")


def remove_stale_partials(folder: str | os.PathLike, *, max_age_s: float = STALE_PARTIAL_AGE_S) -> list[str]:
    """Remove the temporary files that interrupted writes of this tool left in ``folder``.

    Only regular files named by :func:`temp_path` (or its untagged predecessor) are considered,
    not subfolders. A file is removed when its writer is gone: same host and no running process
    of its pid; another host, or no host and pid in the name, and unmodified for ``max_age_s``
    seconds. A file whose pid runs on this host is kept whatever its age (a live run may still
    rename it).

    Returns:
        The removed paths, sorted. A file that vanishes meanwhile (renamed by its writer) or
        cannot be removed is skipped.

    Raises:
        OSError: ``folder`` cannot be listed.
    """
    folder = os.fspath(folder)
    host, now = _host_tag(), time.time()
    removed: list[str] = []
    with os.scandir(folder) as entries:
        candidates = [(e, m) for e in entries if e.name.startswith(".") and (m := _TEMP_NAME.fullmatch(e.name))]
    for entry, match in candidates:
        try:
            if not entry.is_file(follow_symlinks=False):
                continue
            if match["host"] == host:
                stale = not _pid_running(int(match["pid"]))
            else:
                stale = now - entry.stat(follow_symlinks=False).st_mtime > max_age_s
            if stale:
                os.remove(entry.path)
                removed.append(entry.path)
        except OSError:
            continue
    return sorted(removed)


def atomic_write(target: str | os.PathLike, write: Callable[[str], None]) -> None:
    """Write a file so that no reader ever sees it partial: ``write(temp)`` fills a hidden temporary
    file in the target's folder (:func:`temp_path`; same extension, so format-guessing writers
    pick the right one), which is synced and renamed over ``target``.

    Raises:
        ImageWriteError: ``write`` raised an OSError, or the rename failed; names ``target``. The
            temporary file is removed and an existing ``target`` is left untouched.
    """
    target = os.fspath(target)
    folder = os.path.dirname(target) or "."
    # Same folder, hence same filesystem: os.replace is atomic. The name carries host and pid for
    # remove_stale_partials, should this process be killed before it can remove the file.
    temp = temp_path(target, "tmp")
    try:
        write(temp)
        _fsync(temp)
        os.replace(temp, target)
    except BaseException as exc:
        try:
            os.remove(temp)
        except OSError:
            pass
        if isinstance(exc, OSError):
            reason = exc.strerror or str(exc) or type(exc).__name__
            raise ImageWriteError(f"{target}: cannot write ({_one_line(reason)})") from None
        raise
    try:
        _fsync(folder, directory=True)
    except OSError:
        pass  # some filesystems refuse to fsync folders; the file itself is complete


def write_map(path: str | os.PathLike, map_name: str, values: np.ndarray, *, fmt: str,
              normal_convention: str = DEFAULT_NORMAL_CONVENTION,
              metadata: Mapping[str, Any] | None = None) -> None:
    """Write one map atomically in format ``fmt``.

    Args:
        path: target file; its extension must be the format's (``.png``, ``.tif``/``.tiff``,
            ``.exr``); its folder must exist. An existing file is replaced only once the new one
            is completely written and synced.
        map_name: one of ``conventions.OUTPUT_MAP_NAMES``.
        values: ``(H, W, C)`` float32 in the in-memory convention (linear; unit normals, +Y up).
        fmt: a :data:`FORMATS` key. Integer formats: diffuse/specular/basecolor sRGB-encoded,
            roughness/metallic/height linear grey (1 channel), orm linear RGB, normal
            (n + 1) / 2, round to nearest, clipped to range. EXR: linear, normals raw XYZ.
            The height map is always 16-bit in integer formats and float32 in EXR
            (``MapSpec.high_precision``).
        normal_convention: ``opengl`` or ``directx`` (Y flipped in the file).
        metadata: extra attributes; plain keys get the ``surfacenet:`` prefix (``model`` ->
            ``surfacenet:model``), namespaced or capitalised keys are kept; non-scalar values are
            stored as JSON.

    The file gets ``Software = "surfacenet <version>"``, ``surfacenet:map``,
    ``surfacenet:encoding``, ``surfacenet:normal_convention`` and a colour-space attribute: sRGB
    for sRGB-encoded maps, linear Rec. 709 for linear colours, ``data`` for the other maps
    (normal, roughness, metallic, orm, height).

    Raises:
        ValueError: unknown map, format or convention; values of the wrong shape.
        ImageWriteError: the file cannot be written (missing or read-only folder, disk full,
            wrong extension, non-finite values); names the path. Nothing is left behind.
    """
    target = os.fspath(path)
    file_format = _map_format(map_name, get_format(fmt))
    pixels, encoding = _encode_pixels(target, map_name, values, file_format, normal_convention)
    _check_target(target, file_format)

    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, file_format.pixel_type)
    if c == 1:
        spec.channelnames = ("Y",)
    if file_format.compression:
        spec.attribute("compression", file_format.compression)
    spec.attribute("oiio:ColorSpace", _colour_space_name(map_name, encoding))
    attrs = _map_attributes(map_name, encoding, normal_convention, metadata)
    for key, value in attrs.items():
        spec.attribute(key, value)
    if not file_format.custom_metadata:
        own = {k: v for k, v in attrs.items() if k.startswith("surfacenet:")}
        spec.attribute("ImageDescription", json.dumps({"surfacenet": own}, sort_keys=True))

    atomic_write(target, lambda temp: _write_pixels(temp, pixels, spec, file_format.writer))


def read_map(path: str | os.PathLike, map_name: str, *,
             normal_convention: str = DEFAULT_NORMAL_CONVENTION, encoding: str | None = None) -> np.ndarray:
    """Read one map back into the in-memory convention (inverse of :func:`write_map`).

    The encoding is ``encoding`` if given, else the file's ``surfacenet:encoding`` attribute,
    else inferred from the file type (integer files: ``conventions`` integer encoding; float
    files: linear / raw XYZ). The normal convention is the file's
    ``surfacenet:normal_convention`` attribute when present, else ``normal_convention``.

    Returns:
        ``(H, W, C)`` float32, C = the map's channel count.

    Raises:
        ImageReadError: unreadable file (see :func:`read_image`).
        ValueError: unknown map, convention or encoding.
    """
    p = os.fspath(path)
    spec_map = map_spec(map_name)
    _check_convention(normal_convention)
    inp = _open(p)
    try:
        spec = inp.spec()
        stored = _read_channels(inp, p, 0, min(spec.nchannels, spec_map.channels))
        meta = _metadata_from_spec(spec)
        is_float = spec.format.basetype in _FLOAT_TYPES
    finally:
        inp.close()
    if encoding is None:
        encoding = str(meta.get("surfacenet:encoding") or
                       (spec_map.float_encoding if is_float else spec_map.integer_encoding))
    convention = str(meta.get("surfacenet:normal_convention") or normal_convention)
    if convention not in NORMAL_CONVENTIONS:
        convention = normal_convention
    return decode_map(map_name, stored, encoding, convention)
