"""Builders of unusual image files for the I/O tests: ICC profiles and CMYK JPEGs.

OpenImageIO writes neither a CMYK JPEG nor an ICC profile of its own, so the tests make them
here, byte by byte, from the specifications (ICC.1:2001-04 for v2 profiles, ITU-T T.81 for
baseline JPEG), without any imaging library.
"""

from __future__ import annotations

import struct

import numpy as np

# Colorants (D50-adapted XYZ of the red, green, blue primaries) as stored in widely shipped
# profiles: Apple's "Display P3" and Adobe's "AdobeRGB1998.icc", sRGB from "sRGB IEC61966-2.1".
DISPLAY_P3_COLORANTS = ((0.5151, 0.2412, -0.0011), (0.2920, 0.6922, 0.0419), (0.1571, 0.0666, 0.7841))
ADOBE_RGB_COLORANTS = ((0.6097, 0.3111, 0.0195), (0.2053, 0.6257, 0.0609), (0.1492, 0.0632, 0.7446))
SRGB_COLORANTS = ((0.4361, 0.2225, 0.0139), (0.3851, 0.7169, 0.0971), (0.1431, 0.0606, 0.7139))


def _s15f16(v: float) -> bytes:
    return struct.pack(">i", int(round(v * 65536)))


def _xyz_tag(xyz) -> bytes:
    return b"XYZ " + bytes(4) + b"".join(_s15f16(c) for c in xyz)


def _desc_tag(text: str) -> bytes:
    ascii_part = text.encode("ascii") + b"\0"
    # textDescriptionType: ASCII count + text, then empty Unicode and ScriptCode parts.
    return b"desc" + bytes(4) + struct.pack(">I", len(ascii_part)) + ascii_part + bytes(4 + 4 + 2 + 1 + 67)


def _curv_tag(gamma: float | None) -> bytes:
    if gamma is None:  # identity curve
        return b"curv" + bytes(4) + struct.pack(">I", 0)
    return b"curv" + bytes(4) + struct.pack(">IH", 1, int(round(gamma * 256)))


def make_icc_profile(description: str, colorants=None, *, gamma: float | None = 2.2,
                     colour_space: bytes = b"RGB ") -> bytes:
    """A v2 display profile: description, D50 white, optional colorants and gamma tone curves."""
    tags = [(b"desc", _desc_tag(description)), (b"wtpt", _xyz_tag((0.9642, 1.0, 0.8249)))]
    if colorants is not None:
        tags += [(sig, _xyz_tag(c)) for sig, c in zip((b"rXYZ", b"gXYZ", b"bXYZ"), colorants, strict=True)]
        tags += [(sig, _curv_tag(gamma)) for sig in (b"rTRC", b"gTRC", b"bTRC")]
    offset = 128 + 4 + 12 * len(tags)
    table, data = b"", b""
    for sig, body in tags:
        body += bytes(-len(body) % 4)
        table += sig + struct.pack(">II", offset + len(data), len(body))
        data += body
    size = offset + len(data)
    header = (
        struct.pack(">I", size) + b"none" + bytes([2, 0x10, 0, 0]) + b"mntr" + colour_space + b"XYZ "
        + bytes(12) + b"acsp" + b"APPL" + bytes(4 + 4 + 4 + 8 + 4)
        + _s15f16(0.9642) + _s15f16(1.0) + _s15f16(0.8249) + bytes(4 + 16 + 28)
    )
    assert len(header) == 128
    return header + struct.pack(">I", len(tags)) + table + data


# --- CMYK JPEG ---------------------------------------------------------------------------------------

# ITU-T T.81 table K.3: luminance DC code lengths (counts per length 1..16) and symbols.
_DC_BITS = (0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0)
_DC_VALUES = tuple(range(12))
# An AC table holding only end-of-block (symbol 0x00), code "0": every block here is flat.
_AC_BITS = (1,) + (0,) * 15
_AC_VALUES = (0,)


def _huffman_codes(bits, values) -> dict[int, tuple[int, int]]:
    """Canonical Huffman codes (T.81 annex C): symbol -> (code, length)."""
    codes, code, k = {}, 0, 0
    for length, count in enumerate(bits, start=1):
        for _ in range(count):
            codes[values[k]] = (code, length)
            code += 1
            k += 1
        code <<= 1
    return codes


class _BitWriter:
    def __init__(self) -> None:
        self.out = bytearray()
        self.acc = 0
        self.n = 0

    def write(self, code: int, length: int) -> None:
        for i in range(length - 1, -1, -1):
            self.acc = (self.acc << 1) | ((code >> i) & 1)
            self.n += 1
            if self.n == 8:
                self.out.append(self.acc)
                if self.acc == 0xFF:
                    self.out.append(0)  # byte stuffing
                self.acc = self.n = 0

    def flush(self) -> bytes:
        while self.n:
            self.write(1, 1)  # pad with one-bits
        return bytes(self.out)


def _segment(marker: int, payload: bytes) -> bytes:
    return struct.pack(">BBH", 0xFF, marker, len(payload) + 2) + payload


def cmyk_jpeg(blocks: np.ndarray) -> bytes:
    """A baseline 4-component (Adobe CMYK) JPEG whose 8x8 blocks are flat.

    Args:
        blocks: ``(BH, BW, 4)`` uint8 *stored* values per 8x8 block, Adobe convention (stored as
            255 - ink, as Photoshop writes CMYK JPEGs). The image is ``8*BW`` x ``8*BH`` pixels.

    With a quantisation table of ones, a flat block is its DC coefficient alone,
    ``8 * (value - 128)`` (T.81 A.3.3), so the decoder reproduces the values exactly.
    """
    bh, bw, nc = blocks.shape
    assert nc == 4
    dc_codes = _huffman_codes(_DC_BITS, _DC_VALUES)
    ac_eob = _huffman_codes(_AC_BITS, _AC_VALUES)[0]
    writer = _BitWriter()
    previous = [0] * 4
    for by in range(bh):
        for bx in range(bw):
            for c in range(4):  # interleaved MCU: one block of each component
                dc = 8 * (int(blocks[by, bx, c]) - 128)
                diff = dc - previous[c]
                previous[c] = dc
                size = abs(diff).bit_length()
                writer.write(*dc_codes[size])
                if size:
                    writer.write(diff if diff >= 0 else diff + (1 << size) - 1, size)
                writer.write(*ac_eob)
    # APP14 "Adobe" with transform 0: the four components are CMYK, no colour transform.
    adobe = b"Adobe" + struct.pack(">HHHB", 100, 0, 0, 0)
    dqt = bytes([0]) + bytes([1] * 64)
    sof = struct.pack(">BHHB", 8, 8 * bh, 8 * bw, 4) + b"".join(bytes([i + 1, 0x11, 0]) for i in range(4))
    dht = (bytes([0x00]) + bytes(_DC_BITS) + bytes(_DC_VALUES)
           + bytes([0x10]) + bytes(_AC_BITS) + bytes(_AC_VALUES))
    sos = bytes([4]) + b"".join(bytes([i + 1, 0x00]) for i in range(4)) + bytes([0, 63, 0])
    return (b"\xff\xd8" + _segment(0xEE, adobe) + _segment(0xDB, dqt) + _segment(0xC0, sof)
            + _segment(0xC4, dht) + _segment(0xDA, sos) + writer.flush() + b"\xff\xd9")
