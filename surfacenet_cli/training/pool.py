"""The real-material training pool: source conventions, convention checks, dedupe, pbr folders.

Numpy and OpenImageIO only (no torch). ``scripts/build_pool.py`` reads each source family
(Debian game-data packages), converts every material to the project's conventions with the
functions here and writes it in the ``pbr`` layout of :mod:`surfacenet_cli.training.materials`
(``basecolor.png`` sRGB, ``normal.png`` OpenGL (n + 1) / 2, ``roughness.png`` linear, optional
``metallic.png``, ``material.json``), so that a ``material_folder`` data source trains on it.

Conversions (all on stored values in [0, 1] unless said otherwise)
------------------------------------------------------------------
==================================  ============================================================
:func:`flip_green`                  DirectX (+Y down) <-> OpenGL (+Y up) normal maps: g -> 1 - g
                                    on (n + 1) / 2 values (its own inverse)
:func:`gloss_to_roughness`          linear gloss (smoothness) maps: r = 1 - g
:func:`exponent_to_roughness`       a Blinn-Phong exponent n: GGX alpha = sqrt(2 / (n + 2)),
                                    the Beckmann-Phong correspondence of Walter et al. 2007
                                    (alpha_b = sqrt(2 / (n + 2)); GGX and Beckmann alphas are
                                    taken as equal), perceptual r = sqrt(alpha)
:func:`stk_gloss_to_roughness`      SuperTuxKart's gloss layer: exponent n = 2^(10 g + 1)
                                    (its ``SpecularBRDF.frag``), then :func:`exponent_to_roughness`
:func:`unpack_channel`              one channel of a packed texture (e.g. STK's gloss map:
                                    R gloss, G metalness, B emission)
==================================  ============================================================

Checks
------
:func:`normal_statistics` gives a decoded normal map's mean z (1 = flat; a map decoded with the
wrong encoding or stored as a height map shows a low or negative mean z) and mean x, y (near 0
for a tileable surface). :func:`integrability_ratio` tells the green sign without a height map:
a normal field from a height ``h`` has slopes ``p = -nx/nz = dh/dx`` and ``q = -ny/nz = dh/dy``
(y up) whose curl ``dp/dy - dq/dx`` is zero; read with the wrong green sign, ``q`` changes sign
and the curl no longer vanishes. The ratio is the curl energy with the green flipped over the
curl energy as decoded: above 1 the decoded convention is the integrable one. With a height
map, :func:`surfacenet_cli.training.materials.green_contradicts_height` is used as well.

Duplicates
----------
:func:`perceptual_hash` is the DCT hash (pHash): the 32 x 32 area-averaged image, its 2-D DCT-II,
the 8 x 8 lowest frequencies without the DC term, one bit per coefficient above their median
(63 bits). A material is hashed twice: the base colour's luminance and the normal map's slope
magnitude ``sqrt(nx^2 + ny^2)``. Two materials are near duplicates when both Hamming distances
are at most :data:`DUPLICATE_DISTANCE` (:func:`find_duplicates`).
"""

from __future__ import annotations

import fnmatch
import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..colorspace import linear_to_srgb, srgb_to_linear

__all__ = [
    "ALLOWED_LICENCES",
    "DUPLICATE_DISTANCE",
    "MAX_SIDE",
    "PoolMaterial",
    "licence_allowed",
    "copyright_licences",
    "licence_of",
    "flip_green",
    "gloss_to_roughness",
    "exponent_to_roughness",
    "stk_gloss_to_roughness",
    "unpack_channel",
    "decode_normal",
    "normal_statistics",
    "integrability_ratio",
    "slope_correlations",
    "perceptual_hash",
    "hamming",
    "material_hashes",
    "find_duplicates",
    "downscale",
    "write_pbr_folder",
    "srgb_decode",
    "finite_or_none",
]

#: Licences (SPDX-style names, as Debian's copyright files spell them) the pool accepts:
#: public domain, CC0, CC-BY and CC-BY-SA (any version, ported ones included) and the Free Art
#: License. Nothing non-commercial, no-derivatives, GPL-only or custom.
ALLOWED_LICENCES: tuple[str, ...] = ("CC0-1.0", "public-domain", "CC-BY", "CC-BY-SA", "FAL")

#: Largest side of a pool map in pixels (sources are box-downscaled by powers of two to fit).
MAX_SIDE = 512

#: Hamming distance (of 63 bits) up to which two hashes of :func:`perceptual_hash` count as
#: the same picture; both the colour and the normal hash must be this close for a duplicate.
#: Random pictures are about 31 apart; a JPEG re-encode, a rescale, or a recolour of the same
#: picture stays within 4.
DUPLICATE_DISTANCE = 8


def licence_allowed(licence: str) -> bool:
    """Whether a licence name (e.g. ``CC-BY-SA-3.0+``, ``CC0-1.0``) is in :data:`ALLOWED_LICENCES`.

    Names with NC (non-commercial) or ND (no derivatives) parts are refused, and so is anything
    combined with ``and`` (an extra policy, e.g. a trademark policy) or offered with ``or`` only
    when every alternative is refused.
    """
    name = licence.strip()
    if " or " in name:
        return any(licence_allowed(part) for part in name.split(" or "))
    if " and " in name or not name:
        return False
    upper = name.upper()
    if "-NC" in upper or "-ND" in upper:
        return False
    if upper.endswith("PUBLIC-DOMAIN") or upper == "CC0" or upper.startswith("CC0-"):
        return True
    for prefix in ("CC-BY-SA-", "CC-BY-", "FAL-"):
        if upper.startswith(prefix) and upper[len(prefix):len(prefix) + 1].isdigit():
            return True
    return False


def copyright_licences(text: str) -> list[tuple[list[str], str]]:
    """The ``(Files patterns, License name)`` paragraphs of a Debian machine-readable
    (DEP-5) copyright file's text, in file order (the stand-alone licence texts are skipped)."""
    paragraphs = []
    for block in re.split(r"\n\s*\n", text):
        fields: dict[str, str] = {}
        current = None
        for line in block.splitlines():
            if line[:1] in (" ", "\t") and current:
                fields[current] += "\n" + line.strip()
            elif ":" in line:
                current, value = line.split(":", 1)
                current = current.strip()
                fields[current] = value.strip()
        if "Files" in fields and "License" in fields:
            paragraphs.append((fields["Files"].split(), fields["License"].splitlines()[0].strip()))
    return paragraphs


def licence_of(paragraphs: Sequence[tuple[Sequence[str], str]], relative: str) -> str:
    """The licence of a file named as the copyright file names it (e.g. ``data/x/y.png``): the
    last paragraph whose patterns match wins (DEP-5); ``*`` also matches ``/``. "" when none."""
    found = ""
    for patterns, licence in paragraphs:
        if any(fnmatch.fnmatchcase(relative, p) for p in patterns):
            found = licence
    return found


# ------------------------------------------------------------------------------ conversions


def flip_green(normal_stored: np.ndarray) -> np.ndarray:
    """DirectX <-> OpenGL normal map (its own inverse): ``g -> 1 - g`` on (n + 1) / 2 values.

    Shape: ``(H, W, C)`` with ``C >= 3``, values in [0, 1]; returns a float32 copy.
    """
    out = np.array(normal_stored, dtype=np.float32, copy=True)
    if out.ndim != 3 or out.shape[-1] < 3:
        raise ValueError(f"a normal map is (H, W, 3+); got shape {out.shape}")
    out[..., 1] = 1.0 - out[..., 1]
    return out


def gloss_to_roughness(gloss: np.ndarray | float) -> np.ndarray:
    """Linear gloss (smoothness, 1 = mirror) -> perceptual roughness: ``r = 1 - g``, in [0, 1]."""
    return np.clip(1.0 - np.asarray(gloss, dtype=np.float32), 0.0, 1.0)


def exponent_to_roughness(exponent: np.ndarray | float) -> np.ndarray:
    """Blinn-Phong specular exponent ``n`` (> 0) -> perceptual roughness ``r`` in (0, 1].

    ``alpha = sqrt(2 / (n + 2))`` (Walter et al. 2007, the Beckmann width whose lobe matches
    the normalised Blinn-Phong lobe of exponent n) and ``r = sqrt(alpha)`` (GGX alpha = r²).
    n = 0 gives r = 1; n = 32 gives r = 0.49; n = 2046 gives r = 0.18.
    """
    n = np.asarray(exponent, dtype=np.float64)
    if np.any(n < 0):
        raise ValueError("a specular exponent must be >= 0")
    alpha = np.sqrt(2.0 / (n + 2.0))
    return np.sqrt(alpha).astype(np.float32)


def stk_gloss_to_roughness(gloss: np.ndarray | float) -> np.ndarray:
    """SuperTuxKart gloss ``g`` in [0, 1] (its gloss layer's R) -> perceptual roughness.

    STK's renderer shades with the Blinn-Phong exponent ``n = 2^(10 g + 1)`` (2 at g = 0, 2048
    at g = 1), so ``r = exponent_to_roughness(n)``: g = 0 gives 0.84, g = 0.5 gives 0.42, g = 1 gives 0.18.
    """
    g = np.clip(np.asarray(gloss, dtype=np.float64), 0.0, 1.0)
    return exponent_to_roughness(np.exp2(10.0 * g + 1.0))


def unpack_channel(packed: np.ndarray, channel: int | str) -> np.ndarray:
    """One channel of a packed texture, ``(H, W, C)`` -> ``(H, W, 1)`` float32.

    ``channel``: an index or one of ``r g b a``. A one-channel texture is returned as it is
    for any colour channel (a grey file stores one value for all three).
    """
    index = "rgba".index(channel) if isinstance(channel, str) else int(channel)
    packed = np.asarray(packed, dtype=np.float32)
    if packed.ndim == 2:
        packed = packed[..., None]
    if packed.shape[-1] == 1 and index < 3:
        return packed.copy()
    if index >= packed.shape[-1]:
        raise ValueError(f"channel {channel!r} is not in a {packed.shape[-1]}-channel texture")
    return packed[..., index:index + 1].copy()


def decode_normal(normal_stored: np.ndarray) -> np.ndarray:
    """(n + 1) / 2 stored values ``(H, W, 3+)`` -> unit vectors ``(H, W, 3)`` float32, z >= 1e-3."""
    n = np.asarray(normal_stored, dtype=np.float32)[..., :3] * 2.0 - 1.0
    n[..., 2] = np.maximum(n[..., 2], 1e-3)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


# ----------------------------------------------------------------------------------- checks


def normal_statistics(normal: np.ndarray) -> dict[str, float]:
    """Mean x, y, z of decoded unit normals ``(H, W, 3)`` (``mean_z`` = 1 for a flat map), and
    the 5th percentile of z (``p05_z``: how steep the steepest slopes are)."""
    n = np.asarray(normal, dtype=np.float64).reshape(-1, 3)
    return {"mean_x": float(n[:, 0].mean()), "mean_y": float(n[:, 1].mean()),
            "mean_z": float(n[:, 2].mean()), "p05_z": float(np.percentile(n[:, 2], 5))}


def _curl_energy(p: np.ndarray, q: np.ndarray) -> float:
    # Central differences with wrap-around (the maps tile); rows grow downwards, so d/dy(up)
    # is minus d/drow.
    dp_dy = -(np.roll(p, -1, axis=0) - np.roll(p, 1, axis=0)) * 0.5
    dq_dx = (np.roll(q, -1, axis=1) - np.roll(q, 1, axis=1)) * 0.5
    return float(np.mean((dp_dy - dq_dx) ** 2))


def integrability_ratio(normal: np.ndarray) -> float:
    """Curl energy of the slopes with the green flipped over that as decoded (see the module doc).

    ``normal``: ``(H, W, 3)`` unit normals as decoded (+Y up). Above 1: the decoded green sign is
    the integrable one; below 1: the map holds the other convention; near 1 (flat maps, painted
    normals that were never a height field): undecided. Returns 1.0 for a flat map.
    """
    n = np.asarray(normal, dtype=np.float64)
    if n.ndim != 3 or n.shape[-1] != 3:
        raise ValueError(f"normals are (H, W, 3); got shape {n.shape}")
    z = np.maximum(n[..., 2], 1e-3)
    p, q = -n[..., 0] / z, -n[..., 1] / z
    as_decoded, flipped = _curl_energy(p, q), _curl_energy(p, -q)
    if as_decoded <= 1e-20:
        return 1.0 if flipped <= 1e-20 else float("inf")
    return flipped / as_decoded


def slope_correlations(normal: np.ndarray, height: np.ndarray) -> tuple[float, float]:
    """Correlations of decoded normals' x and y with their height map's slopes ``(cx, cy)``.

    ``normal``: ``(H, W, 3)`` as decoded (+Y up); ``height``: ``(H, W)`` or ``(H, W, 1)``, white =
    high, same size. A normal leans against the slope: x goes with ``-dh/dx`` and y with
    ``+dh/drow`` (rows grow downwards), so both are positive for a right reading, both negative
    for an inverted relief (or a depth map), and of opposite signs for a wrong green sign (the
    relative test of :func:`surfacenet_cli.training.materials.green_contradicts_height`).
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

    return corr(n[..., 0], slope_x), corr(n[..., 1], slope_y)


# ------------------------------------------------------------------------------- duplicates


def _dct_matrix(size: int) -> np.ndarray:
    k = np.arange(size)[:, None]
    x = np.arange(size)[None, :]
    return np.cos(np.pi * (2 * x + 1) * k / (2 * size))


_DCT32 = _dct_matrix(32)


def _area_resize(image: np.ndarray, size: int) -> np.ndarray:
    """Area-average a ``(H, W)`` image to ``(size, size)`` (bin edges by rounding)."""
    h, w = image.shape
    rows = np.linspace(0, h, size + 1).round().astype(int)
    cols = np.linspace(0, w, size + 1).round().astype(int)
    csum = np.cumsum(np.cumsum(np.pad(image, ((1, 0), (1, 0))), axis=0), axis=1)
    r0, r1, c0, c1 = rows[:-1, None], rows[1:, None], cols[None, :-1], cols[None, 1:]
    area = np.maximum((r1 - r0) * (c1 - c0), 1)
    return (csum[r1, c1] - csum[r0, c1] - csum[r1, c0] + csum[r0, c0]) / area


def perceptual_hash(image: np.ndarray) -> int:
    """The 63-bit DCT hash of a ``(H, W)`` or ``(H, W, C)`` image (channels averaged).

    At least 32 pixels a side. Equal pictures give equal hashes; rescaled, re-encoded or
    brightness-scaled ones give hashes a few bits apart (:func:`hamming`).
    """
    a = np.asarray(image, dtype=np.float64)
    if a.ndim == 3:
        a = a.mean(axis=-1)
    if a.ndim != 2 or min(a.shape) < 32:
        raise ValueError(f"perceptual_hash needs an image of at least 32x32; got shape {np.shape(image)}")
    small = _area_resize(a, 32)
    coefficients = (_DCT32 @ small @ _DCT32.T)[:8, :8].ravel()[1:]
    bits = coefficients > np.median(coefficients)
    return int(sum(1 << i for i, bit in enumerate(bits) if bit))


def hamming(a: int, b: int) -> int:
    """Number of differing bits of two hashes."""
    return (int(a) ^ int(b)).bit_count()


def material_hashes(basecolor_linear: np.ndarray, normal: np.ndarray) -> tuple[int, int]:
    """(colour hash, normal hash) of a material: base colour luminance (linear Rec. 709) and the
    normal map's slope magnitude ``sqrt(nx^2 + ny^2)`` (decoded unit normals)."""
    c = np.asarray(basecolor_linear, dtype=np.float64)
    lum = c[..., 0] * 0.2126 + c[..., 1] * 0.7152 + c[..., 2] * 0.0722 if c.shape[-1] >= 3 else c[..., 0]
    n = np.asarray(normal, dtype=np.float64)
    return perceptual_hash(lum), perceptual_hash(np.hypot(n[..., 0], n[..., 1]))


def find_duplicates(hashes: Sequence[tuple[int, int]], reference: Sequence[tuple[int, int]] = (),
                    distance: int = DUPLICATE_DISTANCE) -> dict[int, str]:
    """Which of ``hashes`` to drop as near duplicates: ``{index: reason}``.

    An entry is dropped when both its distances to a reference entry, or to an earlier kept
    entry, are at most ``distance``; the reason names the match (``reference N`` / ``entry N``).
    """
    dropped: dict[int, str] = {}
    kept: list[int] = []
    for i, (colour, normal) in enumerate(hashes):
        for j, (rc, rn) in enumerate(reference):
            if hamming(colour, rc) <= distance and hamming(normal, rn) <= distance:
                dropped[i] = f"reference {j}"
                break
        else:
            for j in kept:
                if hamming(colour, hashes[j][0]) <= distance and hamming(normal, hashes[j][1]) <= distance:
                    dropped[i] = f"entry {j}"
                    break
            else:
                kept.append(i)
    return dropped


# ---------------------------------------------------------------------------------- writing


def downscale(values: np.ndarray, max_side: int = MAX_SIDE) -> np.ndarray:
    """Box-filter ``(H, W, C)`` by the smallest power of two that brings both sides to at most
    ``max_side`` (the side is cropped to a multiple of the factor)."""
    factor = 1
    h, w = values.shape[:2]
    while max(h, w) // factor > max_side:
        factor *= 2
    if factor == 1:
        return np.asarray(values, dtype=np.float32)
    h2, w2 = h // factor, w // factor
    c = values.shape[2]
    block = values[: h2 * factor, : w2 * factor].reshape(h2, factor, w2, factor, c)
    return block.mean(axis=(1, 3), dtype=np.float64).astype(np.float32)


@dataclass(frozen=True)
class PoolMaterial:
    """One converted material, ready to write.

    Attributes:
        id: the folder name (``family__name``), unique in the pool.
        basecolor: ``(H, W, 3)`` linear base colour in [0, 1].
        normal: ``(H, W, 3)`` unit normals, OpenGL (+Y up).
        roughness: ``(H, W, 1)`` perceptual roughness in [0, 1].
        metallic: ``(H, W, 1)`` metalness in [0, 1], or None (dielectric).
        record: the manifest entry (JSON-serialisable), copied into ``material.json``.
    """

    id: str
    basecolor: np.ndarray
    normal: np.ndarray
    roughness: np.ndarray
    metallic: np.ndarray | None = None
    record: Mapping[str, Any] = field(default_factory=dict)


def _write_png(path: Path, values: np.ndarray) -> None:
    import OpenImageIO as oiio

    pixels = np.clip(np.round(np.asarray(values, dtype=np.float32) * 255.0), 0, 255).astype(np.uint8)
    if pixels.ndim == 2:
        pixels = pixels[..., None]
    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], pixels.shape[2], oiio.UINT8)
    out = oiio.ImageOutput.create(str(path))
    if out is None or not out.open(str(path), spec):
        raise OSError(f"{path}: cannot write ({oiio.geterror()})")
    ok = out.write_image(pixels)
    out.close()
    if not ok:
        raise OSError(f"{path}: cannot write ({oiio.geterror()})")


def write_pbr_folder(material: PoolMaterial, root: str | Path) -> Path:
    """Write ``root/material.id/`` in the ``pbr`` layout (8-bit PNGs) and return the folder.

    ``basecolor.png`` sRGB-encoded, ``normal.png`` (n + 1) / 2 OpenGL, ``roughness.png`` and
    ``metallic.png`` (when given) linear grey, ``material.json`` = the record with the normal
    convention and encodings the loader reads.
    """
    folder = Path(root) / material.id
    folder.mkdir(parents=True, exist_ok=True)
    _write_png(folder / "basecolor.png", linear_to_srgb(np.clip(material.basecolor, 0.0, 1.0)))
    _write_png(folder / "normal.png", (np.asarray(material.normal) + 1.0) * 0.5)
    _write_png(folder / "roughness.png", np.clip(material.roughness, 0.0, 1.0))
    if material.metallic is not None:
        _write_png(folder / "metallic.png", np.clip(material.metallic, 0.0, 1.0))
    record = dict(material.record)
    record.update({
        "normal_convention": "OpenGL (+Y)",
        "encoding": "basecolor sRGB-encoded; roughness, metallic linear; normal (n+1)/2",
    })
    (folder / "material.json").write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    return folder


def srgb_decode(values: np.ndarray) -> np.ndarray:
    """sRGB-encoded [0, 1] -> linear (re-exported for the build script's readers)."""
    return srgb_to_linear(np.clip(np.asarray(values, dtype=np.float32), 0.0, 1.0)).astype(np.float32)


def finite_or_none(value: float) -> float | None:
    """A float for JSON: None for inf / nan, else rounded to 4 decimals."""
    return None if not math.isfinite(value) else round(float(value), 4)
