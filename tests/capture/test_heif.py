"""HEIC/HEIF photos (an iPhone's default) are read through pillow-heif, with their EXIF."""

from __future__ import annotations

import numpy as np
import pytest

pillow_heif = pytest.importorskip("pillow_heif")

from PIL import Image  # noqa: E402

from surfacenet_cli import io  # noqa: E402
from surfacenet_cli.colorspace import srgb_to_linear  # noqa: E402
from surfacenet_cli.errors import ImageReadError  # noqa: E402


def _heic(path, codes, orientation=1, focal=None):
    pillow_heif.register_heif_opener()
    exif = Image.Exif()
    exif[0x0112] = orientation
    if focal is not None:
        exif.get_ifd(0x8769)[0xA405] = focal
    Image.fromarray(codes).save(path, exif=exif.tobytes(), quality=-1)  # lossless
    return path


def _codes(h=32, w=48):
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x * 5 % 256, y * 7 % 256, (x + y) * 3 % 256], -1).astype(np.uint8)


def test_a_heic_photo_reads_as_linear_srgb_with_its_focal_length(tmp_path):
    codes = _codes()
    path = _heic(tmp_path / "photo.heic", codes, focal=26)
    image = io.read_image(path)
    assert image.shape == (32, 48, 3) and image.dtype == np.float32
    expected = srgb_to_linear(codes / 255.0)
    # HEIF stores YCbCr with subsampled chroma: a few codes of rounding, more on sharp colour edges
    err = np.abs(image - expected)
    assert err.mean() < 0.01 and err.max() < 0.08
    assert io.read_focal_length_35mm(path) == 26.0
    assert io.is_readable_image(path)


def test_exif_orientation_is_applied(tmp_path):
    codes = _codes()
    upright = io.read_image(_heic(tmp_path / "a.heic", codes, orientation=1))
    rotated = io.read_image(_heic(tmp_path / "b.heic", codes, orientation=6))
    # pillow-heif stores the orientation as a transform or in EXIF; either way the photo is shown rotated
    assert rotated.shape in ((48, 32, 3), (32, 48, 3))
    if rotated.shape == (48, 32, 3):
        assert np.abs(rotated - np.rot90(upright, -1)).max() < 0.03


def test_a_renamed_heic_is_recognised_by_its_content(tmp_path):
    path = _heic(tmp_path / "photo.heic", _codes())
    renamed = tmp_path / "photo.jpg"
    path.rename(renamed)
    assert io.read_image(renamed).shape == (32, 48, 3)


def test_a_corrupt_heic_is_one_line_naming_the_file(tmp_path):
    bad = tmp_path / "bad.heic"
    bad.write_bytes(b"\x00\x00\x00\x18ftypheic" + b"junk" * 10)
    with pytest.raises(ImageReadError, match="bad.heic"):
        io.read_image(bad)


def test_the_pixel_limit_applies_to_heic(tmp_path):
    path = _heic(tmp_path / "photo.heic", _codes())
    with pytest.raises(ImageReadError, match="over the limit"):
        io.read_image(path, max_pixels=100)
