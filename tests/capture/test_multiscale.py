"""Multi-scale capture (``estimate_maps(scales=...)``, :mod:`surfacenet_cli.multiscale`).

The expectations are derived independently of the blend's code: a model linear in the photo
makes every pass agree, so the pyramid must give back the full-resolution normals; a model that
sees no slope at full resolution but a tilt on the 2x-averaged photo must give that tilt; a
constant photo, a translation of a tileable photo, and float64 resampling references.
"""

from __future__ import annotations

import numpy as np
import pytest
from onnx_models import local_generator, polynomial_generator

from surfacenet_cli.capture import estimate_maps, pass_grids
from surfacenet_cli.errors import InputError
from surfacenet_cli.multiscale import (
    area_resize,
    bilinear_resize,
    blend_normals,
    normals_to_slopes,
    parse_scales,
    pyramid_shapes,
    smooth,
)
from surfacenet_cli.session import load_generator

TILT = 0.5


def _linear_model(path):
    """Normal = normalise(0.5 x_R, 0.5 x_G, 1): slopes linear in the photo; other maps linear too."""
    linear = np.zeros((10, 3))
    linear[[0, 1, 2], [0, 1, 2]] = 0.4
    linear[3, 0] = linear[4, 1] = 0.5
    linear[6, 2] = 0.3
    bias = np.zeros(10)
    bias[5] = 1.0
    return load_generator(polynomial_generator(path, linear, np.zeros((10, 3)), bias), threads=1)


def _tilt_model(path):
    """Normal x-slope = TILT * (1 - x_R**2): zero on black and white pixels, TILT on their 50 % average."""
    square = np.zeros((10, 3))
    square[3, 0] = -TILT
    bias = np.zeros(10)
    bias[3], bias[5] = TILT, 1.0
    return load_generator(polynomial_generator(path, np.zeros((10, 3)), square, bias), threads=1)


def _estimate(generator, photo, scales, **kwargs):
    maps, _ = estimate_maps(generator, photo.copy(), scales=scales, tile=kwargs.pop("tile", 32),
                            overlap=kwargs.pop("overlap", 8), **kwargs)
    return {name: np.array(v) for name, v in maps.items()}


def test_parse_scales_sorts_and_refuses_bad_lists():
    assert parse_scales("1") == (1,)
    assert parse_scales("4, 1,2") == (1, 2, 4)
    for text, message in [("", "no scale"), ("1,x", "integers"), ("1,2,2", "repeat"), ("2,4", "include 1"),
                          ("0,1", ">= 1"), ("1,128", "at most 64"), ("1,2.5", "integers")]:
        with pytest.raises(ValueError, match=message) as info:
            parse_scales(text)
        assert "\n" not in str(info.value)


def test_area_and_bilinear_resizing_against_float64_references():
    rng = np.random.default_rng(0)
    x = rng.uniform(size=(12, 20, 3))
    blocks = x.reshape(6, 2, 5, 4, 3).mean(axis=(1, 3))  # 2 x 4 boxes
    np.testing.assert_allclose(area_resize(x.astype(np.float32), (6, 5)), blocks, atol=1e-6)
    # Fractional boxes: 5 -> 2 pixels averages [0, 2.5) and [2.5, 5).
    row = np.arange(5.0)[None, :, None]
    np.testing.assert_allclose(area_resize(row.astype(np.float32), (1, 2))[0, :, 0],
                               [(0 + 1 + 0.5 * 2) / 2.5, (0.5 * 2 + 3 + 4) / 2.5], atol=1e-6)
    # Bilinear interpolation reproduces a linear ramp between the first and last coarse centres.
    coarse = (np.arange(8.0) * 2 + 0.5)[:, None, None] * np.ones((1, 3, 1))  # centres of 2-px boxes
    fine = bilinear_resize(coarse.astype(np.float32), (16, 6))[:, 0, 0]
    np.testing.assert_allclose(fine[1:-1], np.arange(1.0, 15.0), atol=1e-5)
    np.testing.assert_allclose(fine[[0, -1]], [0.5, 14.5], atol=1e-6)  # edges held at the outer centres
    wrapped = bilinear_resize(coarse.astype(np.float32), (16, 6), wrap=True)[:, 0, 0]
    np.testing.assert_allclose(wrapped[0], 0.75 * 0.5 + 0.25 * 14.5, atol=1e-5)  # between the last and first


def test_the_residual_blur_is_the_5_tap_binomial():
    impulse = np.zeros((9, 11, 1), np.float32)
    impulse[4, 5] = 1.0
    taps = np.array([1, 4, 6, 4, 1]) / 16
    expected = np.zeros((9, 11))
    expected[2:7, 3:8] = np.outer(taps, taps)
    np.testing.assert_allclose(smooth(impulse)[..., 0], expected, atol=1e-7)
    corner = np.zeros((6, 6, 1), np.float32)
    corner[0, 0] = 1.0
    wrapped = smooth(corner, wrap=True)[..., 0]
    assert wrapped[5, 5] == pytest.approx(taps[1] * taps[1]) and wrapped.sum() == pytest.approx(1.0)
    held = smooth(corner)[..., 0]  # edge held: the mass beyond the edge folds back onto the corner
    assert held[0, 0] == pytest.approx((taps[0] + taps[1] + taps[2]) ** 2) and held[5, 5] == 0


def test_a_model_linear_in_the_photo_gives_the_full_resolution_normals_at_every_scale(tmp_path):
    generator = _linear_model(tmp_path / "linear.onnx")
    photo = np.random.default_rng(1).uniform(0, 1, size=(48, 80, 3)).astype(np.float32)
    single = _estimate(generator, photo, (1,))
    for scales in [(1, 2), (1, 2, 4), (1, 4), (1, 2, 4, 8)]:
        multi = _estimate(generator, photo, scales)
        for name in single:
            np.testing.assert_allclose(multi[name], single[name], atol=2e-5, err_msg=f"{name} at {scales}")
    # Sizes that the scales do not divide: the boxes no longer nest, the passes agree only closely.
    odd = photo[:37, :53]
    single, multi = _estimate(generator, odd, (1,)), _estimate(generator, odd, (1, 2, 4))
    assert multi["normal"].shape == (37, 53, 3)
    np.testing.assert_allclose(np.linalg.norm(multi["normal"], axis=-1), 1.0, atol=1e-5)
    assert np.abs(multi["normal"] - single["normal"]).max() < 0.05
    np.testing.assert_array_equal(multi["diffuse"], single["diffuse"])


def test_a_tilt_only_the_coarse_pass_sees_comes_through_as_its_low_band(tmp_path):
    generator = _tilt_model(tmp_path / "tilt.onnx")
    height, width, edge = 24, 64, 32
    yy, xx = np.mgrid[:height, :width]
    photo = np.ones((height, width, 3), np.float32)
    photo[:, :edge] = ((yy + xx) % 2)[:, :edge, None]  # a black/white checkerboard left of the edge
    single = _estimate(generator, photo, (1,))
    np.testing.assert_allclose(single["normal"], np.broadcast_to([0, 0, 1], photo.shape), atol=1e-6)
    tilted = np.array([TILT, 0, 1]) / np.hypot(TILT, 1)
    for scales in [(1, 2), (1, 2, 4)]:
        normal = _estimate(generator, photo, scales)["normal"]
        coarsest = scales[-1]
        slope = normals_to_slopes(normal)
        np.testing.assert_allclose(normal[:, : edge - 4 * coarsest], np.broadcast_to(tilted, (height, edge - 4 * coarsest, 3)),
                                   atol=1e-6)
        np.testing.assert_allclose(normal[:, edge + 4 * coarsest:], np.broadcast_to([0, 0, 1], (height, width - edge - 4 * coarsest, 3)),
                                   atol=1e-6)
        profile = slope[..., 0]
        np.testing.assert_allclose(profile, np.broadcast_to(profile[:1], profile.shape), atol=1e-6)  # no checkerboard left
        assert np.all(np.diff(profile[0]) <= 1e-6)  # a ramp from the tilt down to flat, without overshoot
        np.testing.assert_allclose(slope[..., 1], 0.0, atol=1e-6)


def test_a_constant_photo_gives_the_same_maps_at_every_scale_setting(tmp_path):
    generator = load_generator(local_generator(tmp_path / "local.onnx"), threads=1)
    photo = np.full((45, 70, 3), [0.2, 0.5, 0.7], np.float32)
    single = _estimate(generator, photo, (1,))
    for scales in [(1, 2), (1, 2, 4), (1, 3)]:
        multi = _estimate(generator, photo, scales)
        for name in single:
            np.testing.assert_allclose(multi[name], single[name], atol=1e-6, err_msg=f"{name} at {scales}")


def test_seamless_multiscale_maps_commute_with_wrapping_the_photo(tmp_path):
    generator = load_generator(local_generator(tmp_path / "local.onnx"), threads=1)
    rng = np.random.default_rng(4)
    photo = area_resize(rng.uniform(0, 1, size=(128, 192, 3)).astype(np.float32), (64, 96))
    shift = (8, 12)  # a multiple of every scale: the pyramids of both photos are translates of each other
    rolled = np.roll(photo, shift, axis=(0, 1))
    base = _estimate(generator, photo, (1, 2, 4), seamless=True)["normal"]
    moved = _estimate(generator, rolled, (1, 2, 4), seamless=True)["normal"]
    np.testing.assert_allclose(moved, np.roll(base, shift, axis=(0, 1)), atol=2e-5)
    # Without seamless the borders are held, not wrapped, so the same comparison fails there.
    base = _estimate(generator, photo, (1, 2, 4))["normal"]
    moved = _estimate(generator, rolled, (1, 2, 4))["normal"]
    assert np.abs(moved - np.roll(base, shift, axis=(0, 1))).max() > 1e-3


@pytest.mark.parametrize("shape", [(1, 9), (7, 3), (33, 50)])
def test_tiny_and_odd_photos_work_at_every_scale(tmp_path, shape):
    generator = load_generator(local_generator(tmp_path / "local.onnx"), threads=1)
    photo = np.random.default_rng(5).uniform(0, 1, size=(*shape, 3)).astype(np.float32)
    maps = _estimate(generator, photo, (1, 2, 4, 8), tile=16, overlap=4)
    assert maps["normal"].shape == (*shape, 3)
    assert np.all(np.isfinite(maps["normal"])) and np.all(maps["normal"][..., 2] > 0)
    np.testing.assert_allclose(np.linalg.norm(maps["normal"], axis=-1), 1.0, atol=1e-5)
    assert pyramid_shapes(*shape, (1, 2, 4, 8))[-1] == (max(1, round(shape[0] / 8)), max(1, round(shape[1] / 8)))


def test_progress_counts_the_tiles_of_every_pass_and_maps_without_normals_run_once(tmp_path):
    generator = load_generator(local_generator(tmp_path / "local.onnx"), threads=1)
    photo = np.random.default_rng(6).uniform(0, 1, size=(90, 130, 3)).astype(np.float32)
    grids = pass_grids(generator, 90, 130, scales=(1, 2, 4), tile=32, overlap=8)
    assert [(g.height, g.width) for g in grids] == [(90, 130), (45, 65), (22, 32)]
    calls = []
    estimate_maps(generator, photo.copy(), scales=(1, 2, 4), tile=32, overlap=8, on_tile=lambda d, t: calls.append((d, t)))
    total = sum(g.count for g in grids)
    assert calls[-1] == (total, total) and all(t == total for _, t in calls)
    assert [d for d, _ in calls] == sorted(d for d, _ in calls)
    assert len(pass_grids(generator, 90, 130, maps=("diffuse",), scales=(1, 2, 4), tile=32, overlap=8)) == 1
    without = _estimate(generator, photo, (1, 2, 4), maps=("diffuse", "roughness"))
    np.testing.assert_array_equal(without["diffuse"], _estimate(generator, photo, (1,))["diffuse"])
    with pytest.raises(InputError, match="start with 1"):
        estimate_maps(generator, photo.copy(), scales=(2, 4))


def test_blend_normals_of_one_level_is_that_level():
    normal = np.random.default_rng(7).normal(size=(5, 6, 3)).astype(np.float32)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    assert blend_normals([normal]) is normal


def test_the_banded_full_resolution_step_equals_the_whole_image_blend():
    from surfacenet_cli.multiscale import blend_slopes, slopes_to_normals

    rng = np.random.default_rng(8)
    shapes = pyramid_shapes(600, 70, (1, 2, 4))  # over two bands of rows
    levels = []
    for h, w in shapes:
        n = rng.normal(size=(h, w, 3)).astype(np.float32)
        n[..., 2] = np.abs(n[..., 2]) + 0.5
        levels.append(n / np.linalg.norm(n, axis=-1, keepdims=True))
    for wrap in (False, True):
        expected = slopes_to_normals(blend_slopes([normals_to_slopes(n) for n in levels], wrap=wrap))
        np.testing.assert_allclose(blend_normals(levels, wrap=wrap), expected, atol=2e-6)
        in_place = levels[0].copy()
        blend_normals([in_place, *levels[1:]], wrap=wrap, out=in_place)
        np.testing.assert_allclose(in_place, expected, atol=2e-6)
