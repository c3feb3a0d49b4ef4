"""Tests of surfacenet_cli.light: the flash estimator and the light-offset channels.

The photos here are written from the image formation in closed form (float64, independently of
the module): a Lambertian surface under a point light at height ``h`` above ``(cx, cy)`` has
radiance ``∝ h / (h² + r²)^{3/2}``, i.e. ``(h² / (h² + r²))^{3/2}`` relative to the foot point.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from surfacenet_cli.light import (
    LIGHT_CHANNELS,
    LIGHT_ENCODING,
    FlashEstimate,
    estimate_flash,
    light_channels,
    light_field,
)
from surfacenet_cli.multiscale import area_resize


def flash_photo(height: int, width: int, cx: float, cy: float, h: float, *, gain: float = 0.7,
                ambient: float = 0.05, albedo: np.ndarray | None = None, clip: bool = False) -> np.ndarray:
    """``(height, width, 3)`` float32 linear photo of a grey Lambertian patch under a point light
    at height ``h`` above the photo point ``(cx, cy)`` (pixel centres at ``j + 0.5, i + 0.5``)."""
    j = np.arange(width, dtype=np.float64) + 0.5
    i = np.arange(height, dtype=np.float64)[:, None] + 0.5
    r2 = (j - cx) ** 2 + (i - cy) ** 2
    y = gain * (h * h / (h * h + r2)) ** 1.5 + ambient
    if albedo is not None:
        y = y * albedo
    if clip:
        y = np.minimum(y, 1.0)
    return np.repeat(y[..., None], 3, axis=2).astype(np.float32)


def blocky_albedo(height: int, width: int, cell: int, lo: float, hi: float, seed: int) -> np.ndarray:
    """A strong texture: cells of independent uniform albedo in [lo, hi] (tiles, planks)."""
    rng = np.random.default_rng(seed)
    cells = rng.uniform(lo, hi, (height // cell + 1, width // cell + 1))
    return np.kron(cells, np.ones((cell, cell)))[:height, :width]


def foot_error(est: FlashEstimate, cx: float, cy: float, h: float) -> float:
    """Foot-point error over the true height: the channels' error at every pixel."""
    return math.hypot(est.x - cx, est.y - cy) / h


# ------------------------------------------------------------------------------ light_channels


def test_contract_names():
    assert LIGHT_ENCODING == "flash-offset"
    assert LIGHT_CHANNELS == 3


def test_light_channels_match_a_float64_hand_computation():
    flash = FlashEstimate(x=37.25, y=-12.5, height=80.0, confidence=0.9)
    ch = light_channels(20, 50, flash)
    assert ch.shape == (20, 50, 3) and ch.dtype == np.float32
    for i, j in [(0, 0), (0, 49), (19, 0), (7, 37), (19, 49)]:
        expect = ((37.25 - (j + 0.5)) / 80.0, ((i + 0.5) - (-12.5)) / 80.0, 1.0)
        np.testing.assert_allclose(ch[i, j].astype(np.float64), expect, rtol=0, atol=1e-6)
    # The pixel whose centre is the foot point sees the light straight above: offsets 0.
    centred = light_channels(10, 10, FlashEstimate(x=4.5, y=6.5, height=3.0, confidence=1.0), dtype=np.float64)
    assert centred.dtype == np.float64
    np.testing.assert_array_equal(centred[6, 4], [0.0, 0.0, 1.0])
    # y points up: the row above the foot point (smaller i) has a negative channel 1.
    assert centred[5, 4, 1] < 0 < centred[7, 4, 1]
    assert centred[6, 3, 0] > 0 > centred[6, 5, 0]


def test_light_channels_without_flash_are_zero():
    ch = light_channels(4, 7, None, dtype=np.float64)
    assert ch.shape == (4, 7, 3) and ch.dtype == np.float64
    assert not ch.any()


def test_light_field_at_coarse_pixel_centres_is_the_area_average():
    """A coarse pass's channels at its pixel centres (in photo pixels) are the area average of
    the photo's channels, for non-integer ratios and through a cascade of two reductions, to a
    hundredth of a coarse pixel (area averaging weighs a partly covered pixel at its centre, not
    at the covered part's, which moves the average by a few thousandths of a pixel a level)."""
    flash = FlashEstimate(x=61.3, y=-20.0, height=45.0, confidence=1.0)
    height, width = 97, 130
    full = light_channels(height, width, flash, dtype=np.float64).astype(np.float32)
    half = area_resize(full, (49, 65))
    quarter = area_resize(half, (24, 33))
    for coarse in (half, quarter):
        h, w = coarse.shape[:2]
        rows = (np.arange(h) + 0.5) * (height / h)
        cols = (np.arange(w) + 0.5) * (width / w)
        got = light_field(flash, rows, cols).transpose(1, 2, 0)
        np.testing.assert_allclose(got, coarse, rtol=0, atol=0.01 * (height / h) / flash.height)


def test_light_field_is_light_channels_at_pixel_centres():
    flash = FlashEstimate(x=3.0, y=9.5, height=12.0, confidence=0.5)
    rows, cols = np.array([0.5, 4.5, 2.5]), np.array([6.5, 0.5])
    field = light_field(flash, rows, cols, dtype=np.float64)
    assert field.shape == (3, 3, 2)
    full = light_channels(5, 7, flash, dtype=np.float64)
    np.testing.assert_array_equal(field.transpose(1, 2, 0), full[np.ix_([0, 4, 2], [6, 0])])
    assert not light_field(None, rows, cols).any()
    with pytest.raises(ValueError, match="must be 1-D"):
        light_field(flash, rows[:, None], cols)


@pytest.mark.parametrize(
    ("args", "kwargs", "message"),
    [
        ((0, 5, None), {}, "height must be a positive integer"),
        ((5, -1, None), {}, "width must be a positive integer"),
        ((5.0, 5, None), {}, "height must be a positive integer"),
        ((5, 5, None), {"dtype": np.int32}, "dtype must be a float type"),
        ((5, 5, (1.0, 2.0, 3.0)), {}, "flash must be a FlashEstimate or None"),
    ],
)
def test_light_channels_rejects_bad_arguments(args, kwargs, message):
    with pytest.raises(ValueError, match=message):
        light_channels(*args, **kwargs)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"x": 1.0, "y": 1.0, "height": 0.0, "confidence": 0.5}, "height must be finite and > 0"),
        ({"x": 1.0, "y": 1.0, "height": math.inf, "confidence": 0.5}, "height must be finite and > 0"),
        ({"x": math.nan, "y": 1.0, "height": 2.0, "confidence": 0.5}, "foot point must be finite"),
        ({"x": 1.0, "y": 1.0, "height": 2.0, "confidence": 1.5}, r"confidence must be in \[0, 1\]"),
    ],
)
def test_flash_estimate_validates(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FlashEstimate(**kwargs)


# ------------------------------------------------------------------------------ estimate_flash


@pytest.mark.parametrize(("rows", "cols", "cx", "cy", "h"), [
    (256, 256, 128.0, 128.0, 190.0),   # centred
    (300, 400, 110.0, 210.0, 260.0),   # off centre, non-square: the axes must not be swapped
    (900, 1200, 700.0, 380.0, 800.0),  # through the block downsampling: answers in photo pixels
])
def test_recovers_a_flash_in_photo_pixels(rows, cols, cx, cy, h):
    est = estimate_flash(flash_photo(rows, cols, cx, cy, h))
    assert est is not None
    assert foot_error(est, cx, cy, h) < 0.01
    assert abs(math.log(est.height / h)) < 0.02
    assert est.confidence > 0.9 or (rows, cols) != (256, 256)


@pytest.mark.parametrize(("cx", "cy", "h"), [(280.0, 128.0, 120.0), (-30.0, 60.0, 150.0)])
def test_recovers_a_foot_point_outside_the_photo(cx, cy, h):
    # The light is beyond a border (a crop): the photo shows one flank of the falloff.
    img = flash_photo(256, 256, cx, cy, h)
    est = estimate_flash(img)
    assert est is not None
    assert not (0.0 <= est.x <= 256.0 and 0.0 <= est.y <= 256.0)
    assert foot_error(est, cx, cy, h) < 0.02
    assert abs(math.log(est.height / h)) < 0.03


def test_off_image_flash_on_texture_is_less_confident_than_a_centred_one():
    # With texture the flank of an off-image falloff looks like a gradient (a lamp beside the
    # patch gives the same): the estimator must say so rather than claim the centred confidence.
    albedo = blocky_albedo(256, 256, 16, 0.7, 1.0, seed=2)
    centred = estimate_flash(flash_photo(256, 256, 128.0, 128.0, 150.0, albedo=albedo), min_confidence=0.0)
    aside = estimate_flash(flash_photo(256, 256, -30.0, 60.0, 150.0, albedo=albedo), min_confidence=0.0)
    assert centred is not None and centred.confidence >= 0.9
    assert aside is None or aside.confidence < 0.5


@pytest.mark.parametrize("h", [90.0, 120.0, 400.0])
def test_clean_photo_heights_beat_the_prior(h):
    # The height prior (0.75 of the long side) must not override a falloff the photo determines.
    est = estimate_flash(flash_photo(256, 256, 128.0, 140.0, h), min_confidence=0.0)
    assert est is not None
    assert foot_error(est, 128.0, 140.0, h) < 0.01
    assert abs(math.log(est.height / h)) < 0.02


def test_horizontal_flip_mirrors_the_foot_point():
    img = flash_photo(200, 240, 90.0, 120.0, 170.0, albedo=blocky_albedo(200, 240, 24, 0.5, 1.0, seed=3))
    est, flipped = estimate_flash(img), estimate_flash(img[:, ::-1])
    assert est is not None and flipped is not None
    assert flipped.x == pytest.approx(240.0 - est.x, abs=0.02 * est.height)
    assert flipped.y == pytest.approx(est.y, abs=0.02 * est.height)
    assert flipped.height == pytest.approx(est.height, rel=0.02)


def test_exposure_does_not_move_the_estimate():
    img = flash_photo(256, 256, 140.0, 100.0, 180.0, gain=0.4, ambient=0.02)
    a, b = estimate_flash(img), estimate_flash(img * np.float32(2.0))
    assert a is not None and b is not None
    assert (b.x, b.y) == pytest.approx((a.x, a.y), abs=0.5)
    assert b.height == pytest.approx(a.height, rel=0.01)


@pytest.mark.parametrize("seed", [0, 1])
def test_strong_albedo_texture_is_tolerated(seed):
    # Tiles of albedo 0.3-1.0 (a 3× range) multiply the falloff.
    h = 260.0
    img = flash_photo(300, 400, 240.0, 130.0, h, albedo=blocky_albedo(300, 400, 20, 0.3, 1.0, seed))
    est = estimate_flash(img)
    assert est is not None
    assert foot_error(est, 240.0, 130.0, h) < 0.1
    assert abs(math.log(est.height / h)) < 0.25


def test_clipped_highlight_is_left_out():
    # The centre saturates at 1 out to ~0.4 h; the clipped plateau must not flatten the falloff.
    img = flash_photo(256, 256, 140.0, 110.0, 170.0, gain=1.1, clip=True)
    assert (img >= 1.0).mean() > 0.1
    est = estimate_flash(img)
    assert est is not None
    assert foot_error(est, 140.0, 110.0, 170.0) < 0.02
    assert abs(math.log(est.height / 170.0)) < 0.05


def test_specular_highlight_at_the_foot_point_keeps_the_foot_point():
    j = np.arange(256) + 0.5
    i = np.arange(256)[:, None] + 0.5
    spot = 0.6 * np.exp(-((j - 150.0) ** 2 + (i - 120.0) ** 2) / (2 * 10.0**2))
    img = flash_photo(256, 256, 150.0, 120.0, 190.0) + spot[..., None].astype(np.float32)
    est = estimate_flash(img)
    assert est is not None
    assert foot_error(est, 150.0, 120.0, 190.0) < 0.03
    assert abs(math.log(est.height / 190.0)) < 0.3


@pytest.mark.parametrize(
    "make",
    [
        pytest.param(lambda: np.full((256, 256, 3), 0.4, np.float32), id="constant"),
        pytest.param(lambda: np.repeat(np.linspace(0.2, 0.8, 320, dtype=np.float32)[None, :, None], 240, 0)
                     .repeat(3, 2), id="linear-gradient"),
        pytest.param(lambda: (0.3 + 0.2 * np.add.outer(np.linspace(0, 1, 200), np.linspace(0, 0.5, 300)))[..., None]
                     .repeat(3, 2).astype(np.float32), id="diagonal-gradient"),
        pytest.param(lambda: (0.4 * blocky_albedo(256, 256, 20, 0.3, 1.0, seed=5))[..., None].repeat(3, 2)
                     .astype(np.float32), id="flat-lit-texture"),
        pytest.param(lambda: np.zeros((64, 64, 3), np.float32), id="black"),
        pytest.param(lambda: np.ones((64, 64, 3), np.float32), id="overexposed"),
    ],
)
def test_no_flash_gives_none(make):
    assert estimate_flash(make()) is None


@pytest.mark.parametrize(
    ("image", "message"),
    [
        (np.zeros((32, 32), np.float32), r"must be \(H, W, 3\)"),
        (np.zeros((32, 32, 4), np.float32), r"must be \(H, W, 3\)"),
        (np.zeros((32, 32, 3), np.uint8), "got dtype uint8"),
        ([[0.0, 0.0, 0.0]], "must be a numpy array"),
    ],
)
def test_bad_images_raise(image, message):
    with pytest.raises(ValueError, match=message):
        estimate_flash(image)


def test_photos_too_small_to_tell_have_no_flash():
    img = flash_photo(64, 64, 32.0, 32.0, 50.0)
    assert estimate_flash(img) is not None
    assert estimate_flash(np.ascontiguousarray(img[:7])) is None


def test_non_finite_values_raise():
    img = flash_photo(64, 64, 32.0, 32.0, 50.0)
    img[:, :] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        estimate_flash(img)


@pytest.mark.parametrize("value", [-0.1, 1.5])
def test_min_confidence_out_of_range_raises(value):
    with pytest.raises(ValueError, match=r"min_confidence must be in \[0, 1\]"):
        estimate_flash(flash_photo(64, 64, 32.0, 32.0, 50.0), min_confidence=value)


def test_min_confidence_filters():
    # A light 2.3 long sides up lights the photo nearly evenly: a flash, but a weak one.
    img = flash_photo(256, 256, 128.0, 140.0, 600.0)
    est = estimate_flash(img, min_confidence=0.0)
    assert est is not None and 0.0 < est.confidence < 1.0
    assert estimate_flash(img, min_confidence=est.confidence) == est
    assert estimate_flash(img, min_confidence=min(1.0, est.confidence + 1e-6)) is None


def test_estimate_feeds_light_channels():
    img = flash_photo(120, 160, 70.0, 50.0, 110.0)
    est = estimate_flash(img)
    assert est is not None
    ch = light_channels(120, 160, est)
    exact = light_channels(120, 160, FlashEstimate(x=70.0, y=50.0, height=110.0, confidence=1.0))
    np.testing.assert_allclose(ch, exact, atol=0.02)


def test_importing_the_estimator_does_not_import_torch():
    # light.py is part of the capture path, which runs without torch.
    import subprocess
    import sys

    code = "import sys, surfacenet_cli.light; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)
