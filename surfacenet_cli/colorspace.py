"""Colour handling of the capture path: the sRGB transfer function and source colour spaces.

Everything inside surfacenet is linear sRGB (Rec. 709 primaries, D65). Photos arrive encoded in
some RGB colour space; :func:`to_linear_srgb` (float values) and :func:`codes_to_linear_srgb`
(8/16-bit codes, through lookup tables) decode them using the registry
:data:`SOURCE_COLOURSPACES`, and :func:`colourspace_from_icc` / :func:`colourspace_from_name`
identify a file's colour space from its ICC profile or its colour-space attribute.

The sRGB transfer function is implemented here, exactly as IEC 61966-2-1 defines it (float math,
no lookup table); the other colour spaces go through colour-science (``colour.RGB_to_RGB`` with
the named colourspaces, decoding their own transfer functions, Bradford chromatic adaptation
where the white points differ). colour-science is imported only when such a file turns up.

Values outside [0, 1] are allowed everywhere: a wide-gamut colour (pure Display P3 red) becomes a
linear sRGB triplet with components above 1 and below 0; callers decide whether to clip.

numpy only: this module never imports torch.
"""

from __future__ import annotations

import re
import struct
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache

import numpy as np

__all__ = [
    "SourceColourspace",
    "SOURCE_COLOURSPACES",
    "REC709_LUMA",
    "srgb_to_linear",
    "linear_to_srgb",
    "get_colourspace",
    "to_linear_srgb",
    "codes_to_linear_srgb",
    "colourspace_from_name",
    "colourspace_from_icc",
]

#: Luminance weights of linear sRGB / Rec. 709 primaries (R, G, B).
REC709_LUMA: tuple[float, float, float] = (0.2126, 0.7152, 0.0722)

# IEC 61966-2-1:1999, section 4.7 (decoding) and 5.2 (encoding).
_SRGB_DECODE_KNEE = 0.04045
_SRGB_ENCODE_KNEE = 0.0031308
_SRGB_SLOPE = 12.92
_SRGB_OFFSET = 0.055
_SRGB_GAMMA = 2.4

# colour.RGB_to_RGB works in float64; converting a large photo in row blocks of this many pixels
# keeps its temporaries at tens of MB instead of several GB.
_CHUNK_PIXELS = 1 << 20


def _as_float(x) -> np.ndarray:
    a = np.asarray(x)
    return a if np.issubdtype(a.dtype, np.floating) else a.astype(np.float64)


def srgb_to_linear(x):
    """sRGB decoding (EOTF, IEC 61966-2-1): encoded value -> linear value.

    ``x / 12.92`` for ``x <= 0.04045``, else ``((x + 0.055) / 1.055) ** 2.4``. Values below 0 take
    the linear segment and values above 1 the power segment (as colour-science does), so the
    function is monotonic everywhere and :func:`linear_to_srgb` inverts it.

    Shape: any; dtype: float arrays keep their dtype, everything else becomes float64.
    """
    a = _as_float(x)
    power = np.power((np.maximum(a, _SRGB_DECODE_KNEE) + _SRGB_OFFSET) / (1 + _SRGB_OFFSET), _SRGB_GAMMA)
    return np.where(a <= _SRGB_DECODE_KNEE, a / _SRGB_SLOPE, power).astype(a.dtype, copy=False)


def linear_to_srgb(x):
    """sRGB encoding (inverse EOTF, IEC 61966-2-1): linear value -> encoded value.

    ``12.92 * x`` for ``x <= 0.0031308``, else ``1.055 * x ** (1 / 2.4) - 0.055``. No clipping.

    Shape: any; dtype: float arrays keep their dtype, everything else becomes float64.
    """
    a = _as_float(x)
    power = (1 + _SRGB_OFFSET) * np.power(np.maximum(a, _SRGB_ENCODE_KNEE), 1 / _SRGB_GAMMA) - _SRGB_OFFSET
    return np.where(a <= _SRGB_ENCODE_KNEE, a * _SRGB_SLOPE, power).astype(a.dtype, copy=False)


def _gamma(g: float) -> Callable[[np.ndarray], np.ndarray]:
    def decode(a: np.ndarray) -> np.ndarray:
        # Pure power laws are odd-extended so that negative values stay finite and monotonic.
        return np.sign(a) * np.power(np.abs(a), g)

    return decode


@dataclass(frozen=True)
class SourceColourspace:
    """An RGB colour space photos may be encoded in.

    Attributes:
        name: the registry key, shown to users.
        colour_name: the colourspace's name in ``colour.RGB_COLOURSPACES``; None for colour spaces
            sharing sRGB's primaries and white, which need no matrix.
        decode: for ``colour_name is None`` only: the transfer function to linear.
        aliases: other spellings (ICC descriptions, OIIO / OCIO names); compared after lower-casing
            and removing everything but letters and digits.
    """

    name: str
    colour_name: str | None
    decode: Callable[[np.ndarray], np.ndarray] | None = None
    aliases: tuple[str, ...] = ()


SOURCE_COLOURSPACES: dict[str, SourceColourspace] = {
    cs.name: cs
    for cs in (
        SourceColourspace(
            "sRGB", None, srgb_to_linear,
            ("srgb_rec709_scene", "srgb_rec709_display", "srgb_texture", "sRGB IEC61966-2.1",
             "sRGB IEC61966-2-1", "sRGB built-in", "sRGB v4 ICC preference"),
        ),
        SourceColourspace(
            "linear sRGB", None, lambda a: a,
            ("lin_rec709_scene", "lin_rec709", "lin_srgb", "linear", "scene_linear", "Linear Rec.709",
             "linear Rec.709 (sRGB)"),
        ),
        SourceColourspace("gamma 2.2 Rec.709", None, _gamma(2.2), ("g22_rec709_scene", "g22_rec709")),
        SourceColourspace("gamma 1.8 Rec.709", None, _gamma(1.8), ("g18_rec709_scene", "g18_rec709")),
        SourceColourspace(
            "Display P3", "Display P3", None,
            ("Apple Display P3", "P3 Display", "srgb_p3d65_scene", "srgb_p3d65_display", "DisplayP3",
             "sRGB Encoded P3-D65"),
        ),
        SourceColourspace(
            "Adobe RGB (1998)", "Adobe RGB (1998)", None,
            ("Adobe RGB", "AdobeRGB1998", "AdobeRGB", "Compatible with Adobe RGB (1998)",
             "g22_adobergb_scene", "Gamma 2.2 Encoded AdobeRGB"),
        ),
        SourceColourspace("ProPhoto RGB", "ProPhoto RGB", None, ("ROMM RGB", "ROMM-RGB")),
        SourceColourspace("ITU-R BT.2020", "ITU-R BT.2020", None, ("Rec.2020", "Rec. ITU-R BT.2020", "BT.2020")),
    )
}


def _key(text: str) -> str:
    return re.sub(r"[^a-z0-9]", "", text.lower())


def _alias_table() -> dict[str, str]:
    table = {}
    for cs in SOURCE_COLOURSPACES.values():
        for spelling in (cs.name, *cs.aliases):
            table[_key(spelling)] = cs.name
    return table


_ALIASES = _alias_table()


def get_colourspace(name: str) -> SourceColourspace:
    """The registry entry of ``name`` (or of one of its aliases).

    Raises ``ValueError`` listing the valid names when ``name`` is unknown.
    """
    found = _ALIASES.get(_key(name))
    if found is None:
        raise ValueError(
            f"unknown colour space {name!r}; valid colour spaces: {', '.join(SOURCE_COLOURSPACES)}"
        )
    return SOURCE_COLOURSPACES[found]


def colourspace_from_name(name: str) -> str | None:
    """Registry name of a colour space spelled ``name`` (ICC description, OIIO name...), else None."""
    return _ALIASES.get(_key(name))


def _colour():
    # colour-science warns at import about optional packages (scipy, matplotlib) that the
    # functions used here do not need.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import colour

    return colour


def to_linear_srgb(rgb: np.ndarray, source: str) -> np.ndarray:
    """Decode RGB values encoded in colour space ``source`` to linear sRGB.

    Args:
        rgb: ``(..., 3)`` encoded values, nominally in [0, 1].
        source: a name or alias of :data:`SOURCE_COLOURSPACES`.

    Returns:
        ``(..., 3)`` float32 linear sRGB (Rec. 709 primaries, D65). Out-of-gamut colours keep
        components below 0 or above 1.

    Raises:
        ValueError: unknown ``source`` (the message lists the valid names) or last axis not 3.
    """
    cs = get_colourspace(source)
    a = np.asarray(rgb, dtype=np.float32)
    if a.shape[-1:] != (3,):
        raise ValueError(f"expected (..., 3) RGB values, got shape {a.shape}")
    if cs.colour_name is None:
        return np.ascontiguousarray(cs.decode(a), dtype=np.float32)
    colour = _colour()
    flat = a.reshape(-1, 3)
    out = np.empty_like(flat)
    for start in range(0, flat.shape[0], _CHUNK_PIXELS):
        block = flat[start:start + _CHUNK_PIXELS]
        out[start:start + _CHUNK_PIXELS] = colour.RGB_to_RGB(
            block, cs.colour_name, "sRGB", chromatic_adaptation_transform="Bradford",
            apply_cctf_decoding=True, apply_cctf_encoding=False,
        )
    return out.reshape(a.shape)


def _decoding_lut(cs: SourceColourspace, max_code: int) -> np.ndarray:
    """float32 table: integer code -> linear value in the source's own primaries (float64 math)."""
    x = np.arange(max_code + 1, dtype=np.float64) / max_code
    if cs.colour_name is None:
        return cs.decode(x).astype(np.float32)
    return np.asarray(_colour().RGB_COLOURSPACES[cs.colour_name].cctf_decoding(x), dtype=np.float32)


_LUTS: dict[tuple[str, int], np.ndarray] = {}


def codes_to_linear_srgb(codes: np.ndarray, source: str) -> np.ndarray:
    """Decode integer codes (uint8 or uint16) encoded in ``source`` to linear sRGB.

    The same result as ``to_linear_srgb(codes / max_code, source)`` (to float32 rounding), but
    through a lookup table of the transfer function, then the 3x3 primaries matrix of
    colour-science for colour spaces other than sRGB: a 2048^2 photo decodes in tens of
    milliseconds and needs no temporary larger than the output.

    Args:
        codes: ``(..., 3)`` uint8 or uint16 array (any strides).
        source: a name or alias of :data:`SOURCE_COLOURSPACES`.

    Returns:
        ``(..., 3)`` float32, C-contiguous, linear sRGB.
    """
    cs = get_colourspace(source)
    codes = np.asarray(codes)
    if codes.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"expected uint8 or uint16 codes, got {codes.dtype}")
    if codes.shape[-1:] != (3,):
        raise ValueError(f"expected (..., 3) RGB codes, got shape {codes.shape}")
    max_code = int(np.iinfo(codes.dtype).max)
    key = (cs.name, max_code)
    if key not in _LUTS:
        _LUTS[key] = _decoding_lut(cs, max_code)
    out = _LUTS[key][codes]  # fancy indexing: a new C-contiguous array whatever the strides of codes
    if cs.colour_name is not None:
        matrix = _to_srgb_matrix(cs.colour_name).T.astype(np.float32)
        flat = out.reshape(-1, 3)
        for start in range(0, flat.shape[0], _CHUNK_PIXELS):
            flat[start:start + _CHUNK_PIXELS] = flat[start:start + _CHUNK_PIXELS] @ matrix
    return out


@cache
def _to_srgb_matrix(colour_name: str) -> np.ndarray:
    """3x3 matrix: linear RGB in ``colour_name`` -> linear sRGB (Bradford adaptation)."""
    colour = _colour()
    return np.asarray(colour.matrix_RGB_to_RGB(colour.RGB_COLOURSPACES[colour_name],
                                               colour.RGB_COLOURSPACES["sRGB"], "Bradford"))


# --- ICC profiles ---------------------------------------------------------------------------------

# ICC profile connection space white (D50), ICC.1:2010 section 7.2.16.
_ICC_D50 = np.array([0.9642, 1.0, 0.8249])
# Colorants of real profiles are rounded to s15Fixed16 and to the profile maker's own white-point
# arithmetic; the colour spaces in the registry differ from each other by more than 0.05.
_COLORANT_TOLERANCE = 0.006


@cache
def _d50_colorants(colour_name: str) -> np.ndarray:
    """(3, 3) rows = D50-adapted XYZ of the R, G, B primaries, as an ICC profile stores them."""
    colour = _colour()
    cs = colour.RGB_COLOURSPACES[colour_name]
    white = colour.xy_to_XYZ(cs.whitepoint)
    adapt = colour.adaptation.matrix_chromatic_adaptation_VonKries(white, _ICC_D50, "Bradford")
    return (adapt @ cs.matrix_RGB_to_XYZ).T


def _icc_tags(profile: bytes) -> dict[bytes, bytes]:
    count = struct.unpack_from(">I", profile, 128)[0]
    tags = {}
    for i in range(min(count, 256)):
        sig, offset, size = struct.unpack_from(">4sII", profile, 132 + 12 * i)
        tags[sig] = profile[offset:offset + size]
    return tags


def _icc_xyz(tag: bytes) -> np.ndarray | None:
    if len(tag) < 20 or tag[:4] != b"XYZ ":
        return None
    return np.array(struct.unpack_from(">3i", tag, 8), dtype=np.float64) / 65536.0


def _icc_description(tag: bytes) -> str:
    kind = tag[:4]
    if kind == b"desc" and len(tag) >= 12:  # ICC v2 textDescriptionType: 7-bit ASCII part
        n = struct.unpack_from(">I", tag, 8)[0]
        return tag[12:12 + n].split(b"\0")[0].decode("latin-1")
    if kind == b"mluc" and len(tag) >= 28:  # ICC v4 multiLocalizedUnicodeType: first record
        length, offset = struct.unpack_from(">II", tag, 20)
        return tag[offset:offset + length].decode("utf-16-be", "replace")
    return ""


def _icc_is_linear(tag: bytes | None) -> bool:
    """A ``curv`` tag with no entries (identity) or gamma 1.0."""
    if tag is None or tag[:4] != b"curv" or len(tag) < 12:
        return False
    count = struct.unpack_from(">I", tag, 8)[0]
    if count == 0:
        return True
    return count == 1 and len(tag) >= 14 and struct.unpack_from(">H", tag, 12)[0] == 256


def colourspace_from_icc(profile: bytes) -> str | None:
    """Registry name of the RGB colour space an ICC profile describes, or None if unrecognised.

    Matrix/TRC RGB profiles are identified by their colorants (``rXYZ``, ``gXYZ``, ``bXYZ``,
    compared to each registry colour space's primaries adapted to D50 with Bradford), so any
    vendor's spelling of "Display P3" or "Adobe RGB" is recognised; other profiles by their
    description. sRGB primaries with an identity tone curve are ``linear sRGB``. Non-RGB profiles
    (grey, CMYK) and malformed data give None.
    """
    profile = bytes(profile)
    try:
        if len(profile) < 132 or profile[16:20] != b"RGB ":
            return None
        tags = _icc_tags(profile)
        colorants = [_icc_xyz(tags.get(sig, b"")) for sig in (b"rXYZ", b"gXYZ", b"bXYZ")]
        if all(c is not None for c in colorants):
            measured = np.stack(colorants)
            for cs in SOURCE_COLOURSPACES.values():
                name = cs.colour_name or "sRGB"
                if np.abs(measured - _d50_colorants(name)).max() <= _COLORANT_TOLERANCE:
                    if cs.colour_name is None:
                        return "linear sRGB" if _icc_is_linear(tags.get(b"rTRC")) else "sRGB"
                    return cs.name
        return colourspace_from_name(_icc_description(tags.get(b"desc", b"")))
    except (struct.error, UnicodeDecodeError, IndexError):
        return None
