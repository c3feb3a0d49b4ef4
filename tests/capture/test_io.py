"""Image I/O: photo reading, map writing/reading, atomic writes, bad files.

Files are written with OpenImageIO directly (or byte by byte, see ``image_files.py``) and the
expectations are computed independently: colour-science for colour, numpy for orientation,
the map conventions' formulas for encodings.
"""

from __future__ import annotations

import os
import struct
import warnings
import zlib

import numpy as np
import OpenImageIO as oiio
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from image_files import ADOBE_RGB_COLORANTS, DISPLAY_P3_COLORANTS, cmyk_jpeg, make_icc_profile

from surfacenet_cli import __version__
from surfacenet_cli import io as sio
from surfacenet_cli.conventions import MAP_NAMES, MAPS, NORMAL_CONVENTIONS
from surfacenet_cli.errors import ImageReadError, ImageWriteError, InputError

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    colour = pytest.importorskip("colour")

H, W = 20, 28  # non-square, not a multiple of 8 or 16 (JPEG/EXR blocks)


def eotf(codes):
    """Reference sRGB decoding (colour-science), float64."""
    return colour.models.eotf_sRGB(np.asarray(codes, dtype=np.float64))


def oetf(linear):
    return colour.cctf_encoding(np.asarray(linear, dtype=np.float64), function="sRGB")


def write_oiio(path, pixels, pixel_type=None, **attrs):
    """Write ``pixels`` (H, W, C) as they are with OIIO; ``attrs`` become spec attributes."""
    pixels = np.ascontiguousarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, pixel_type or str(pixels.dtype))
    spec.attribute("oiio:UnassociatedAlpha", 1)
    for key, value in attrs.items():
        key = key.replace("__", ":")
        if isinstance(value, bytes):
            spec.attribute(key, oiio.TypeDesc(f"uint8[{len(value)}]"), np.frombuffer(value, np.uint8))
        else:
            spec.attribute(key, value)
    out = oiio.ImageOutput.create(str(path))
    assert out is not None and out.open(str(path), spec), oiio.geterror()
    assert out.write_image(pixels), out.geterror()
    assert out.close()
    return str(path)


def read_oiio(path, fmt="float"):
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    spec = inp.spec()
    data = inp.read_image(fmt)
    inp.close()
    return data if data.ndim == 3 else data[:, :, None], spec


def random_codes(shape, dtype=np.uint8, seed=0):
    return np.random.default_rng(seed).integers(0, np.iinfo(dtype).max + 1, shape, dtype=dtype)


def random_map(name, seed=0, shape=(H, W)):
    rng = np.random.default_rng(seed)
    if name == "normal":
        n = rng.normal(size=(*shape, 3))
        n[..., 2] = np.abs(n[..., 2]) + 0.1
        return (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)
    return rng.random((*shape, MAPS[name].channels)).astype(np.float32)


# --- formats --------------------------------------------------------------------------------------------


def test_format_registry():
    assert set(sio.FORMATS) == {"png", "png16", "tiff", "exr", "exr32"}
    assert {f.name: (f.extension, f.pixel_type) for f in sio.FORMATS.values()} == {
        "png": ("png", "uint8"), "png16": ("png", "uint16"), "tiff": ("tif", "uint16"),
        "exr": ("exr", "half"), "exr32": ("exr", "float"),
    }
    with pytest.raises(ValueError) as err:
        sio.get_format("jpeg")
    assert "jpeg" in str(err.value) and "png16" in str(err.value) and "exr32" in str(err.value)


def test_readable_extensions():
    exts = sio.list_readable_extensions()
    assert {"jpg", "jpeg", "png", "tif", "tiff", "exr", "hdr", "webp"} <= set(exts)
    assert not {"null", "term", "zfile", "z"} & set(exts)
    assert all(e == e.lower() and not e.startswith(".") for e in exts)
    assert sio.is_readable_image("a/B.JPG") and sio.is_readable_image("x.exr")
    assert not sio.is_readable_image("notes.txt") and not sio.is_readable_image("README")


# --- map round trips --------------------------------------------------------------------------------------


def _step(fmt: sio.FileFormat) -> float:
    return 1.0 / fmt.max_code if fmt.integer else 0.0


@pytest.mark.parametrize("map_name", MAP_NAMES)
@pytest.mark.parametrize("fmt_name", list(sio.FORMATS))
def test_write_read_round_trip(tmp_path, fmt_name, map_name):
    fmt = sio.FORMATS[fmt_name]
    values = random_map(map_name, seed=hash(map_name) % 100)
    path = tmp_path / f"m_{map_name}.{fmt.extension}"
    sio.write_map(path, map_name, values, fmt=fmt_name, metadata={"model": "tiny-net", "model_sha256": "ab" * 32})
    assert os.listdir(tmp_path) == [path.name]  # no temp file left behind

    back = sio.read_map(path, map_name)
    assert back.dtype == np.float32 and back.shape == values.shape

    stored, spec = read_oiio(path)
    assert spec.nchannels == MAPS[map_name].channels
    assert str(spec.format) == fmt.pixel_type
    encoding = MAPS[map_name].integer_encoding if fmt.integer else MAPS[map_name].float_encoding
    # Stored values, by the conventions' formulas (independently of surfacenet's encoder).
    if fmt.integer and encoding == "srgb":
        expected = oetf(values)
    elif fmt.integer and encoding == "normal":
        expected = (values.astype(np.float64) + 1) / 2
    else:
        expected = values.astype(np.float64)
    # Half a code step, plus float32 rounding of the encoder's arithmetic (ties may go either way).
    tolerance = 0.5 * _step(fmt) + 2e-6 if fmt.integer else (2.0 ** -11 if fmt.pixel_type == "half" else 0.0)
    np.testing.assert_allclose(stored, expected, rtol=0 if fmt.integer else tolerance, atol=tolerance if fmt.integer else 1e-7)

    # Read back within one quantisation step of the file's encoding.
    if fmt.integer and encoding == "srgb":
        np.testing.assert_allclose(oetf(back), oetf(values), atol=0.5 * _step(fmt) + 1e-6)
    elif fmt.integer:
        scale = 2.0 if encoding == "normal" else 1.0
        np.testing.assert_allclose(back, values, atol=scale * 0.5 * _step(fmt) + 1e-6)
    elif fmt.pixel_type == "half":
        np.testing.assert_allclose(back, values, rtol=2.0 ** -11, atol=1e-7)
    else:
        np.testing.assert_array_equal(back, values)

    meta = sio.read_metadata(path)
    assert meta["Software"] == f"surfacenet {__version__}"
    assert meta["surfacenet:map"] == map_name
    assert meta["surfacenet:encoding"] == encoding
    assert meta["surfacenet:normal_convention"] == "opengl"
    assert meta["surfacenet:model"] == "tiny-net"
    assert meta["surfacenet:model_sha256"] == "ab" * 32


@pytest.mark.parametrize("fmt_name", ["png", "exr"])
def test_write_accepts_strided_views(tmp_path, fmt_name):
    """Maps sliced channels-last out of a (10, H, W) model output are not C-contiguous."""
    stacked = np.random.default_rng(0).random((10, H, W)).astype(np.float32)
    hwc = np.moveaxis(stacked, 0, -1)
    for name, channels in (("diffuse", slice(0, 3)), ("roughness", slice(6, 7)), ("specular", slice(7, 10))):
        path = tmp_path / f"{name}.{sio.FORMATS[fmt_name].extension}"
        sio.write_map(path, name, hwc[:, ::-1, channels], fmt=fmt_name)
        tol = 1e-3 if fmt_name == "exr" else 0.01
        np.testing.assert_allclose(sio.read_map(path, name), hwc[:, ::-1, channels], atol=tol)


@settings(max_examples=60, deadline=None)
@given(name=st.sampled_from(MAP_NAMES), fmt_name=st.sampled_from(list(sio.FORMATS)),
       convention=st.sampled_from(NORMAL_CONVENTIONS), seed=st.integers(0, 2**31 - 1))
def test_encode_decode_are_inverse(name, fmt_name, convention, seed):
    fmt = sio.FORMATS[fmt_name]
    values = random_map(name, seed=seed, shape=(3, 5))
    stored, encoding = sio.encode_map(name, values, integer=fmt.integer, normal_convention=convention)
    if fmt.integer:
        assert stored.min() >= 0.0 and stored.max() <= 1.0
        stored = np.rint(stored * fmt.max_code) / fmt.max_code
    back = sio.decode_map(name, stored, encoding, convention)
    assert back.shape == values.shape and back.dtype == np.float32
    if fmt.integer and encoding == "srgb":
        np.testing.assert_allclose(oetf(back), oetf(values), atol=0.5 / fmt.max_code + 2e-6)
    else:
        step = (2.0 if encoding == "normal" else 1.0) * 0.5 / fmt.max_code if fmt.integer else 0.0
        np.testing.assert_allclose(back, values, atol=step + 2e-6)


def test_integer_encodings_golden_codes(tmp_path):
    """Hand-computed 8-bit codes of constant maps."""
    shape = (16, 16)
    cases = {
        "diffuse": (np.full((*shape, 3), 0.5, np.float32), 188),  # 255 * 1.055 * 0.5**(1/2.4) - 0.055 = 187.5 -> 188
        "roughness": (np.full((*shape, 1), 0.2, np.float32), 51),  # linear: 0.2 * 255
        "specular": (np.full((*shape, 3), 0.04, np.float32), 56),  # sRGB(0.04) = 0.2209 -> 56.3
        "normal": (np.tile(np.float32([0.6, 0.0, 0.8]), (*shape, 1)), None),
    }
    for name, (values, code) in cases.items():
        path = tmp_path / f"{name}.png"
        sio.write_map(path, name, values, fmt="png")
        stored, _ = read_oiio(path, "uint8")
        if code is not None:
            assert np.all(stored == code), (name, np.unique(stored))
    stored, _ = read_oiio(tmp_path / "normal.png", "uint8")
    np.testing.assert_array_equal(stored[0, 0], [204, 128, 230])  # (0.6, 0, 0.8) -> 203.9, 127.5, 229.5


def test_exr_normals_are_raw_xyz(tmp_path):
    values = np.tile(np.float32([-0.6, 0.0, 0.8]), (16, 16, 1))
    sio.write_map(tmp_path / "n.exr", "normal", values, fmt="exr32")
    stored, _ = read_oiio(tmp_path / "n.exr")
    np.testing.assert_array_equal(stored, values)


def test_integer_values_are_clipped_and_rounded(tmp_path):
    values = np.zeros((16, 16, 1), np.float32)
    values[0, :4, 0] = [-0.3, 1.7, 0.5 / 255 + 1e-4, 0.5 / 255 - 1e-4]
    sio.write_map(tmp_path / "r.png", "roughness", values, fmt="png")
    stored, _ = read_oiio(tmp_path / "r.png", "uint8")
    np.testing.assert_array_equal(stored[0, :4, 0], [0, 255, 1, 0])


@pytest.mark.parametrize("fmt_name", ["png", "png16", "tiff", "exr", "exr32"])
def test_directx_flips_green_only(tmp_path, fmt_name):
    fmt = sio.FORMATS[fmt_name]
    values = random_map("normal", seed=5)
    gl, dx = tmp_path / f"gl.{fmt.extension}", tmp_path / f"dx.{fmt.extension}"
    sio.write_map(gl, "normal", values, fmt=fmt_name)
    sio.write_map(dx, "normal", values, fmt=fmt_name, normal_convention="directx")
    stored_gl, _ = read_oiio(gl)
    stored_dx, _ = read_oiio(dx)
    np.testing.assert_array_equal(stored_dx[..., [0, 2]], stored_gl[..., [0, 2]])
    flipped = 1.0 - stored_gl[..., 1] if fmt.integer else -stored_gl[..., 1]
    np.testing.assert_allclose(stored_dx[..., 1], flipped, atol=1.01 * _step(fmt) + 1e-7)
    assert sio.read_metadata(dx)["surfacenet:normal_convention"] == "directx"
    # The file says which convention it holds, so reading gives the in-memory (OpenGL) normal.
    tol = 1.01 * 2 * _step(fmt) + (2e-3 if fmt.pixel_type == "half" else 1e-6)
    np.testing.assert_allclose(sio.read_map(dx, "normal"), values, atol=tol)


def test_read_map_without_metadata_uses_format_and_arguments(tmp_path):
    """Files from other tools: encoding from the file type, convention from the caller."""
    n = np.float32([0.6, 0.0, 0.8])
    codes = np.tile(np.rint((n * np.float32([1, -1, 1]) + 1) / 2 * 255).astype(np.uint8), (16, 16, 1))
    path = write_oiio(tmp_path / "foreign_normal.png", codes)
    np.testing.assert_allclose(sio.read_map(path, "normal", normal_convention="directx")[3, 3], n, atol=1.01 / 255)
    np.testing.assert_allclose(sio.read_map(path, "normal")[3, 3], n * [1, -1, 1], atol=1.01 / 255)
    grey = write_oiio(tmp_path / "albedo.png", np.full((16, 16, 1), 188, np.uint8))
    assert sio.read_map(grey, "diffuse").shape == (16, 16, 3)
    np.testing.assert_allclose(sio.read_map(grey, "diffuse"), eotf(188 / 255), atol=1e-6)
    np.testing.assert_allclose(sio.read_map(grey, "diffuse", encoding="linear"), 188 / 255, atol=1e-6)


def test_read_map_picks_the_map_channels(tmp_path):
    rgba = random_codes((16, 16, 4))
    got = sio.read_map(write_oiio(tmp_path / "albedo.png", rgba), "diffuse")
    np.testing.assert_allclose(got, eotf(rgba[..., :3] / 255), atol=1e-6)
    rgb = random_codes((16, 16, 3), np.uint16)
    got = sio.read_map(write_oiio(tmp_path / "rough.tif", rgb), "roughness")
    assert got.shape == (16, 16, 1)
    np.testing.assert_allclose(got[..., 0], rgb[..., 0] / 65535, atol=1e-7)


def test_metadata_keys_and_values(tmp_path):
    meta = {"model": "m", "Copyright": "me", "other:key": 3, "config": {"tile": 256}, "flag": True}
    for fmt_name in ("png", "tiff", "exr"):
        path = tmp_path / f"d.{sio.FORMATS[fmt_name].extension}"
        sio.write_map(path, "roughness", np.zeros((16, 16), np.float32), fmt=fmt_name, metadata=meta)
        back = sio.read_metadata(path)
        assert back["surfacenet:model"] == "m"
        assert back["surfacenet:config"] == '{"tile": 256}'
        assert back["surfacenet:flag"] == "true"
        if fmt_name != "tiff":  # TIFF keeps only surfacenet:* (in its description)
            spec = read_oiio(path)[1]
            assert spec.get_string_attribute("other:key") == "3"
            assert spec.get_string_attribute("Copyright") == "me"


def test_colour_space_attributes(tmp_path):
    sio.write_map(tmp_path / "d.exr", "diffuse", random_map("diffuse"), fmt="exr")
    sio.write_map(tmp_path / "n.exr", "normal", random_map("normal"), fmt="exr")
    sio.write_map(tmp_path / "d.png", "diffuse", random_map("diffuse"), fmt="png")
    assert read_oiio(tmp_path / "d.exr")[1].get_string_attribute("oiio:ColorSpace") == "lin_rec709_scene"
    assert read_oiio(tmp_path / "n.exr")[1].get_string_attribute("oiio:ColorSpace") == "data"
    assert read_oiio(tmp_path / "d.png")[1].get_string_attribute("oiio:ColorSpace") == "srgb_rec709_scene"


def _png_chunks(path):
    data = open(path, "rb").read()
    chunks, pos = [], 8
    while pos < len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        chunks.append(kind.decode("latin-1"))
        pos += 12 + length
    return chunks


def test_png_colour_chunks(tmp_path):
    """Colour maps say sRGB; data maps carry no gAMA/sRGB/iCCP chunk that a viewer could apply."""
    for name in MAP_NAMES:
        sio.write_map(tmp_path / f"{name}.png", name, random_map(name), fmt="png16")
        chunks = set(_png_chunks(tmp_path / f"{name}.png"))
        if MAPS[name].integer_encoding == "srgb":
            assert "sRGB" in chunks
        else:
            assert not {"gAMA", "sRGB", "iCCP", "cHRM"} & chunks, chunks
        assert "tEXt" in chunks or "iTXt" in chunks or "zTXt" in chunks  # the metadata


def test_write_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="valid formats"):
        sio.write_map(tmp_path / "a.png", "diffuse", random_map("diffuse"), fmt="gif")
    with pytest.raises(ValueError, match="valid maps"):
        sio.write_map(tmp_path / "a.png", "albedo", random_map("diffuse"), fmt="png")
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        sio.write_map(tmp_path / "a.png", "diffuse", np.zeros((16, 16, 1), np.float32), fmt="png")
    with pytest.raises(ValueError, match="opengl"):
        sio.write_map(tmp_path / "a.png", "normal", random_map("normal"), fmt="png", normal_convention="vulkan")
    with pytest.raises(ImageWriteError, match="a.png.*exr"):
        sio.write_map(tmp_path / "a.png", "diffuse", random_map("diffuse"), fmt="exr")
    bad = random_map("diffuse")
    bad[2, 3, 1] = np.nan
    with pytest.raises(ImageWriteError, match="NaN"):
        sio.write_map(tmp_path / "a.png", "diffuse", bad, fmt="png")
    assert os.listdir(tmp_path) == []


# --- atomic writes --------------------------------------------------------------------------------------


def _good_file(tmp_path):
    path = tmp_path / "out_diffuse.png"
    sio.write_map(path, "diffuse", random_map("diffuse", seed=1), fmt="png")
    return path, path.read_bytes()


# Exception classes, instantiated per test: a shared instance would keep its traceback, and the
# OIIO objects of write_map's frame, alive until the interpreter exits.
@pytest.mark.parametrize("failure", [lambda: OSError("disk full"), KeyboardInterrupt])
def test_failed_write_keeps_existing_file_and_leaves_no_temp(tmp_path, monkeypatch, failure):
    path, before = _good_file(tmp_path)
    failure = failure()

    def half_write(filename, pixels, spec, writer):
        with open(filename, "wb") as f:
            f.write(b"\x89PNG partial")
        raise failure

    monkeypatch.setattr(sio, "_write_pixels", half_write)
    expected = ImageWriteError if isinstance(failure, OSError) else KeyboardInterrupt
    with pytest.raises(expected) as err:
        sio.write_map(path, "diffuse", random_map("diffuse", seed=2), fmt="png")
    if expected is ImageWriteError:
        assert str(path) in str(err.value) and "disk full" in str(err.value)
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == [path.name]


def test_failed_rename_leaves_no_temp(tmp_path, monkeypatch):
    path, before = _good_file(tmp_path)

    def refuse(src, dst):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(sio.os, "replace", refuse)
    with pytest.raises(ImageWriteError, match="Permission denied"):
        sio.write_map(path, "diffuse", random_map("diffuse", seed=2), fmt="png")
    assert path.read_bytes() == before and os.listdir(tmp_path) == [path.name]


def test_temp_file_keeps_extension_and_hides(tmp_path, monkeypatch):
    seen = []
    real = sio._write_pixels

    def spy(filename, pixels, spec, writer):
        seen.append(os.path.basename(filename))
        real(filename, pixels, spec, writer)

    monkeypatch.setattr(sio, "_write_pixels", spy)
    sio.write_map(tmp_path / "x_normal.exr", "normal", random_map("normal"), fmt="exr")
    assert seen[0].startswith(".x_normal.exr.tmp-") and seen[0].endswith(".exr")
    assert os.listdir(tmp_path) == ["x_normal.exr"]


def test_unwritable_targets(tmp_path):
    with pytest.raises(ImageWriteError, match="does not exist"):
        sio.write_map(tmp_path / "nope" / "a.png", "roughness", np.zeros((16, 16)), fmt="png")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ImageWriteError, match="not a folder"):
        sio.write_map(tmp_path / "file" / "a.png", "roughness", np.zeros((16, 16)), fmt="png")
    (tmp_path / "dir.png").mkdir()
    with pytest.raises(ImageWriteError, match="folder"):
        sio.write_map(tmp_path / "dir.png", "roughness", np.zeros((16, 16)), fmt="png")
    # /proc refuses new files even to root.
    with pytest.raises(ImageWriteError, match="/proc/surfacenet_test.png"):
        sio.write_map("/proc/surfacenet_test.png", "roughness", np.zeros((16, 16)), fmt="png")


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root ignores folder permissions")
def test_read_only_folder(tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        with pytest.raises(ImageWriteError, match="not writable"):
            sio.write_map(folder / "a.png", "roughness", np.zeros((16, 16)), fmt="png")
    finally:
        folder.chmod(0o755)


def test_odd_file_names(tmp_path):
    name = "my photo; été 日本 $(x).png"
    codes = random_codes((16, 24, 3))
    src = write_oiio(tmp_path / name, codes)
    np.testing.assert_allclose(sio.read_image(src), eotf(codes / 255), atol=1e-6)
    out = tmp_path / "out; é 日本_diffuse.png"
    sio.write_map(out, "diffuse", random_map("diffuse"), fmt="png")
    assert sio.read_map(out, "diffuse").shape == (H, W, 3)


# --- reading photos ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("ext, dtype", [("png", np.uint8), ("png", np.uint16), ("tif", np.uint8),
                                        ("tif", np.uint16), ("bmp", np.uint8), ("tga", np.uint8),
                                        ("ppm", np.uint8), ("ppm", np.uint16)])
def test_integer_photos_are_srgb(tmp_path, ext, dtype):
    codes = random_codes((H, W, 3), dtype)
    path = write_oiio(tmp_path / f"p.{ext}", codes)
    got = sio.read_image(path)
    assert got.dtype == np.float32 and got.shape == (H, W, 3) and got.flags.c_contiguous
    np.testing.assert_allclose(got, eotf(codes / np.iinfo(dtype).max), atol=1e-6)


@pytest.mark.parametrize("ext", ["jpg", "webp"])
def test_lossy_photos_decode_as_srgb(tmp_path, ext):
    codes = random_codes((H, W, 3))
    path = write_oiio(tmp_path / f"p.{ext}", codes)
    decoded, _ = read_oiio(path, "uint8")  # what the codec gives back
    np.testing.assert_allclose(sio.read_image(path), eotf(decoded / 255), atol=1e-6)


@pytest.mark.parametrize("ext, pixel_type, rtol", [("exr", "half", 2.0 ** -11), ("exr", "float", 0.0),
                                                   ("tif", "float", 0.0)])
def test_float_photos_are_linear(tmp_path, ext, pixel_type, rtol):
    linear = (np.random.default_rng(2).random((H, W, 3)) * 4).astype(np.float32)  # HDR values above 1
    path = write_oiio(tmp_path / f"p.{ext}", linear, pixel_type)
    np.testing.assert_allclose(sio.read_image(path), linear, rtol=rtol, atol=1e-6)


def test_radiance_hdr_is_linear(tmp_path):
    linear = (np.random.default_rng(2).random((H, W, 3)) * 4 + 0.05).astype(np.float32)
    got = sio.read_image(write_oiio(tmp_path / "p.hdr", linear, "float"))
    # RGBE: an 8-bit mantissa per channel under the exponent of the brightest channel.
    assert np.all(np.abs(got - linear) <= linear.max(axis=-1, keepdims=True) / 64)


def test_alpha_is_dropped_not_premultiplied(tmp_path):
    codes = random_codes((H, W, 4))
    codes[..., 3] = np.arange(W, dtype=np.uint8)[None, :] * 9  # alpha from 0 to 243
    for ext in ("png", "tif"):
        got = sio.read_image(write_oiio(tmp_path / f"rgba.{ext}", codes))
        np.testing.assert_allclose(got, eotf(codes[..., :3] / 255), atol=1e-6)


@pytest.mark.parametrize("channels", [1, 2])
def test_grey_becomes_rgb(tmp_path, channels):
    codes = random_codes((H, W, channels), np.uint16)
    got = sio.read_image(write_oiio(tmp_path / "grey.png", codes))
    assert got.shape == (H, W, 3)
    for c in range(3):
        np.testing.assert_allclose(got[..., c], eotf(codes[..., 0] / 65535), atol=1e-6)


def test_exif_orientation_6_rotates_clockwise(tmp_path):
    codes = random_codes((H, W, 3))
    for ext in ("png", "tif"):
        got = sio.read_image(write_oiio(tmp_path / f"rot.{ext}", codes, Orientation=6))
        assert got.shape == (W, H, 3)
        # Orientation 6: the stored image must be turned 90 degrees clockwise to be viewed.
        np.testing.assert_allclose(got, eotf(np.rot90(codes, k=-1) / 255), atol=1e-6)
    jpeg = write_oiio(tmp_path / "rot.jpg", codes, Orientation=6)
    decoded, _ = read_oiio(jpeg, "uint8")
    np.testing.assert_allclose(sio.read_image(jpeg), eotf(np.rot90(decoded, k=-1) / 255), atol=1e-6)


@pytest.mark.parametrize("orientation", range(1, 9))
def test_every_exif_orientation_matches_oiio_reorient(tmp_path, orientation):
    codes = random_codes((H, W, 3), seed=orientation)
    path = write_oiio(tmp_path / "o.png", codes, Orientation=orientation)
    reference = oiio.ImageBufAlgo.reorient(oiio.ImageBuf(path)).get_pixels(oiio.UINT8)
    np.testing.assert_allclose(sio.read_image(path), eotf(reference / 255), atol=1e-6)


def test_cmyk_jpeg(tmp_path):
    ink = np.random.default_rng(4).integers(0, 256, (3, 4, 4), dtype=np.uint8)  # per 8x8 block
    path = tmp_path / "cmyk.jpg"
    path.write_bytes(cmyk_jpeg(255 - ink))  # Adobe CMYK JPEGs store 255 - ink
    got = sio.read_image(path)
    assert got.shape == (24, 32, 3)
    cmyk = np.repeat(np.repeat(ink, 8, axis=0), 8, axis=1) / 255.0
    rgb = (1 - cmyk[..., :3]) * (1 - cmyk[..., 3:])  # naive CMYK -> RGB, sRGB-encoded
    np.testing.assert_allclose(oetf(got), rgb, atol=0.51 / 255 + 1e-6)


def test_display_p3_png_red_maps_outside_srgb(tmp_path):
    codes = np.zeros((16, 16, 3), np.uint8)
    codes[..., 0] = 255
    icc = make_icc_profile("Display P3", DISPLAY_P3_COLORANTS)
    got = sio.read_image(write_oiio(tmp_path / "p3.png", codes, ICCProfile=icc))
    expected = colour.RGB_to_RGB([1.0, 0.0, 0.0], "Display P3", "sRGB", apply_cctf_decoding=True,
                                 chromatic_adaptation_transform="Bradford")
    np.testing.assert_allclose(got[5, 5], expected, atol=1e-5)
    assert got[5, 5, 0] > 1.2 and got[5, 5, 1] < 0 and got[5, 5, 2] < 0


@pytest.mark.parametrize("ext", ["jpg", "tif"])
def test_adobe_rgb_icc_is_converted(tmp_path, ext):
    codes = np.zeros((16, 16, 3), np.uint8)
    codes[..., 1] = 255  # pure Adobe green: far outside sRGB
    icc = make_icc_profile("Adobe RGB (1998)", ADOBE_RGB_COLORANTS, gamma=563 / 256)
    path = write_oiio(tmp_path / f"adobe.{ext}", codes, ICCProfile=icc)
    decoded, _ = read_oiio(path, "uint8")
    expected = colour.RGB_to_RGB(decoded[5, 5] / 255, "Adobe RGB (1998)", "sRGB", apply_cctf_decoding=True,
                                 chromatic_adaptation_transform="Bradford")
    np.testing.assert_allclose(sio.read_image(path)[5, 5], expected, atol=1e-5)


def test_exif_colour_space_2_means_adobe_rgb(tmp_path):
    codes = random_codes((16, 16, 3))
    path = write_oiio(tmp_path / "cam.tif", codes, Exif__ColorSpace=2)
    expected = colour.RGB_to_RGB(codes / 255, "Adobe RGB (1998)", "sRGB", apply_cctf_decoding=True,
                                 chromatic_adaptation_transform="Bradford")
    np.testing.assert_allclose(sio.read_image(path), expected, atol=1e-5)


def test_png_tagged_linear_is_not_decoded(tmp_path):
    codes = random_codes((16, 16, 3), np.uint16)
    path = write_oiio(tmp_path / "lin.png", codes, oiio__ColorSpace="lin_rec709_scene")  # gAMA 1.0
    np.testing.assert_allclose(sio.read_image(path), codes / 65535, atol=1e-7)


def test_unknown_icc_profile_is_treated_as_srgb(tmp_path):
    codes = random_codes((16, 16, 3))
    odd = ((0.55, 0.25, 0.0), (0.3, 0.7, 0.05), (0.1, 0.05, 0.75))
    path = write_oiio(tmp_path / "odd.png", codes, ICCProfile=make_icc_profile("Mystery", odd))
    np.testing.assert_allclose(sio.read_image(path), eotf(codes / 255), atol=1e-6)


def test_read_pixels_gives_stored_values(tmp_path):
    codes = random_codes((16, 20, 4), np.uint16)
    path = write_oiio(tmp_path / "raw.png", codes, Orientation=6)
    got = sio.read_pixels(path)
    assert got.shape == (16, 20, 4) and got.dtype == np.float32
    np.testing.assert_allclose(got, codes / 65535, atol=1e-7)


# --- bad files ----------------------------------------------------------------------------------------------


def _png_claiming(tmp_path, width, height):
    """A valid small PNG whose header is patched to claim ``width`` x ``height`` (fixed CRC)."""
    data = bytearray(open(write_oiio(tmp_path / "small.png", random_codes((16, 16, 3))), "rb").read())
    assert data[12:16] == b"IHDR"
    data[16:24] = struct.pack(">II", width, height)
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
    path = tmp_path / "bomb.png"
    path.write_bytes(bytes(data))
    return str(path)


def _bad_files(tmp_path):
    for ext in ("jpg", "png", "tif", "exr", "hdr"):
        whole = open(write_oiio(tmp_path / f"whole.{ext}", random_codes((64, 64, 3))), "rb").read()
        (tmp_path / f"truncated.{ext}").write_bytes(whole[: len(whole) * 2 // 3])
    png = bytearray(open(tmp_path / "whole.png", "rb").read())
    png[len(png) // 2] ^= 0xFF  # one flipped byte: the chunk CRC no longer matches
    (tmp_path / "flipped.png").write_bytes(bytes(png))
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "text.png").write_text("this is not a picture\n" * 20)
    (tmp_path / "notes.xyz").write_text("hello\n")
    (tmp_path / "folder.png").mkdir()
    write_oiio(tmp_path / "tiny.png", random_codes((1, 1, 3)))
    write_oiio(tmp_path / "thin.png", random_codes((15, 200, 3)))
    nan = np.ones((16, 16, 3), np.float32)
    nan[3, 4, 1] = np.nan
    write_oiio(tmp_path / "nan.exr", nan, "float")
    inf = np.ones((16, 16, 3), np.float32)
    inf[0, 0, 0] = np.inf
    write_oiio(tmp_path / "inf.exr", inf, "half")
    return {
        "missing.jpg": "no such file",
        "empty.png": "empty file",
        "truncated.jpg": "truncated",
        "truncated.png": "truncated",
        "truncated.tif": "truncated",
        "truncated.exr": "truncated",
        "truncated.hdr": "truncated",
        "flipped.png": "corrupt",
        "text.png": "not a readable image",
        "notes.xyz": "unsupported image format .xyz",
        "folder.png": "folder",
        "tiny.png": "1x1 pixels is too small; the minimum side is 16 px",
        "thin.png": "minimum side is 16",
        "nan.exr": "NaN or infinite",
        "inf.exr": "NaN or infinite",
    }


def test_bad_files_raise_one_line_errors_naming_the_file(tmp_path, capfd):
    for name, reason in _bad_files(tmp_path).items():
        path = str(tmp_path / name)
        with pytest.raises(ImageReadError) as err:
            sio.read_image(path)
        message = str(err.value)
        assert path in message and reason in message, message
        assert "\n" not in message
    # Codecs print nothing of their own (libpng would write "libpng error: ..." on fd 2).
    assert capfd.readouterr().err == ""


def test_stderr_works_after_a_silenced_decode(tmp_path, capfd):
    whole = open(write_oiio(tmp_path / "whole.png", random_codes((64, 64, 3))), "rb").read()
    (tmp_path / "cut.png").write_bytes(whole[: len(whole) // 2])
    with pytest.raises(ImageReadError, match="truncated"):
        sio.read_image(tmp_path / "cut.png")
    os.write(2, b"still here\n")
    assert capfd.readouterr().err == "still here\n"


def test_minimum_side_is_accepted(tmp_path):
    assert sio.read_image(write_oiio(tmp_path / "ok.png", random_codes((16, 16, 3)))).shape == (16, 16, 3)


def test_pixel_limit_checked_on_header_before_decoding(tmp_path):
    bomb = _png_claiming(tmp_path, 200_000, 200_000)  # 4e10 pixels claimed, 1 KB of data
    with pytest.raises(ImageReadError, match=r"bomb\.png: 200000x200000 pixels is over the limit"):
        sio.read_image(bomb)


@pytest.mark.parametrize("side", [20_000, 60_000])
def test_implausible_headers_are_refused_without_decoding(tmp_path, side):
    # OIIO 3 refuses headers claiming far more data than the file holds; surfacenet's own limit
    # (below) covers plausible files.
    with pytest.raises(ImageReadError, match=r"bomb\.png: .*(claims|over the limit)"):
        sio.read_image(_png_claiming(tmp_path, side, side))


def test_pixel_limit_is_checked_before_decoding(tmp_path, monkeypatch):
    path = write_oiio(tmp_path / "p.png", random_codes((40, 40, 3)))

    def no_decoding(*args, **kwargs):
        raise AssertionError("pixels decoded before the size check")

    monkeypatch.setattr(sio, "_read_channels", no_decoding)
    with pytest.raises(ImageReadError, match=r"p\.png: 40x40 pixels is over the limit of 1000 pixels"):
        sio.read_image(path, max_pixels=1000)
    with pytest.raises(ImageReadError, match="too small"):
        sio.read_image(write_oiio(tmp_path / "s.png", random_codes((15, 15, 3))))


def test_pixel_limit_argument_and_environment(tmp_path, monkeypatch):
    path = write_oiio(tmp_path / "p.png", random_codes((20, 30, 3)))
    with pytest.raises(ImageReadError, match="over the limit of 599 pixels"):
        sio.read_image(path, max_pixels=599)
    assert sio.read_image(path, max_pixels=600).shape == (20, 30, 3)
    monkeypatch.setenv(sio.MAX_PIXELS_ENV, "500")
    with pytest.raises(ImageReadError, match=f"p.png: .*limit of 500 pixels.*{sio.MAX_PIXELS_ENV}"):
        sio.read_image(path)
    assert sio.read_image(path, max_pixels=10_000).shape == (20, 30, 3)  # the argument wins
    monkeypatch.setenv(sio.MAX_PIXELS_ENV, "lots")
    with pytest.raises(InputError, match=sio.MAX_PIXELS_ENV):
        sio.read_image(path)
    monkeypatch.delenv(sio.MAX_PIXELS_ENV)
    assert sio.max_pixels_limit() == sio.DEFAULT_MAX_PIXELS == 16384 * 16384


def test_read_map_and_metadata_report_bad_files(tmp_path):
    (tmp_path / "text.png").write_text("nope")
    for fn in (lambda p: sio.read_map(p, "diffuse"), sio.read_metadata, sio.read_pixels):
        with pytest.raises(ImageReadError, match="text.png"):
            fn(str(tmp_path / "text.png"))

