"""Capture with a model that takes light channels: the flash estimate reaches every tile, flips
turn the channels with the image, and ``flash=None`` means "light unknown"."""

from __future__ import annotations

import numpy as np
import pytest
from onnx_models import contract_json, conv_generator

from surfacenet_cli.capture import estimate_maps
from surfacenet_cli.conventions import CHANNEL_SLICES
from surfacenet_cli.light import FlashEstimate, light_channels
from surfacenet_cli.session import load_generator
from surfacenet_cli.symmetry import FLIP_COUNTS, apply, symmetries

VECTOR = slice(3, 5)


def _moved_flash(flash: FlashEstimate, sym, height: int, width: int) -> tuple[FlashEstimate, int, int]:
    """Where the flash is on the grid that ``sym`` (transpose, then flips) makes of H x W."""
    x, y, h, w = flash.x, flash.y, height, width
    if sym.transpose:
        x, y, h, w = y, x, w, h
    if sym.hflip:
        x = w - x
    if sym.vflip:
        y = h - y
    return FlashEstimate(x=x, y=y, height=flash.height, confidence=flash.confidence), h, w


@pytest.mark.parametrize("sym", symmetries(8))
def test_apply_turns_the_light_channels_with_the_flash(sym):
    """The channels of a flash, transformed with the image, are the channels of the moved flash."""
    height, width = 6, 10
    flash = FlashEstimate(x=13.0, y=-2.5, height=7.0, confidence=1.0)
    photo = np.random.default_rng(1).uniform(-1, 1, (height, width, 3)).astype(np.float32)
    batch = np.concatenate([photo, light_channels(height, width, flash)], -1).transpose(2, 0, 1)[None]
    moved, h, w = _moved_flash(flash, sym, height, width)
    got = apply(np.ascontiguousarray(batch), sym, VECTOR)
    np.testing.assert_allclose(got[0, 3:].transpose(1, 2, 0), light_channels(h, w, moved), atol=1e-6)
    np.testing.assert_array_equal(got[0, :3], apply(batch, sym)[0, :3])


def _light_weight() -> tuple[np.ndarray, np.ndarray]:
    """A per-pixel model whose normal points at the light: (n_x, n_y, n_z) = (c_x, c_y, 1) before
    normalisation (conventions' frame), other maps from the photo."""
    weight = np.zeros((10, 6, 1, 1), np.float32)
    bias = np.zeros(10, np.float32)
    for k in range(3):
        weight[CHANNEL_SLICES["diffuse"].start + k, k] = 0.5
    n = CHANNEL_SLICES["normal"].start
    weight[n, 3], weight[n + 1, 4], bias[n + 2] = 1.0, 1.0, 1.0
    return weight, bias


@pytest.fixture
def light_model(tmp_path):
    weight, bias = _light_weight()
    meta = contract_json(map_range=(-1.0, 1.0), light="flash-offset", tile=32, overlap=8)
    return load_generator(conv_generator(tmp_path / "light.onnx", weight, bias, metadata=meta), threads=1)


def _expected_normals(height: int, width: int, flash: FlashEstimate) -> np.ndarray:
    c = light_channels(height, width, flash, dtype=np.float64)
    v = np.stack([np.clip(c[..., 0], -1, 1), np.clip(c[..., 1], -1, 1), np.ones((height, width))], -1)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@pytest.mark.parametrize("flips", FLIP_COUNTS)
def test_every_tile_knows_where_the_flash_is(light_model, flips):
    """Over 3 x 4 tiles of 32 px and with flip averaging, the normals of the light-following model
    are those of the photo's flash at every pixel (tiles far from it included)."""
    height, width = 70, 100
    flash = FlashEstimate(x=30.0, y=20.0, height=40.0, confidence=0.9)
    photo = np.random.default_rng(2).uniform(0.1, 0.9, (height, width, 3)).astype(np.float32)
    maps, grid = estimate_maps(light_model, photo.copy(), tile=32, overlap=8, flips=flips, flash=flash)
    assert grid.count > 4
    np.testing.assert_allclose(maps["normal"], _expected_normals(height, width, flash), atol=2e-3)
    # Multi-scale: the coarse passes get the channels at their pixel centres in photo pixels
    # (what area averaging the photo's channels would give), so the same flash.
    multi, _ = estimate_maps(light_model, photo.copy(), tile=32, overlap=8, flips=flips, flash=flash, scales=(1, 2))
    np.testing.assert_allclose(multi["normal"], _expected_normals(height, width, flash), atol=2e-3)
    # Light unknown: zeros in, flat normals out.
    flat, _ = estimate_maps(light_model, photo.copy(), tile=32, overlap=8, flips=flips, flash=None)
    np.testing.assert_allclose(flat["normal"], np.broadcast_to([0.0, 0.0, 1.0], flat["normal"].shape), atol=1e-5)


def test_auto_finds_the_flash_of_a_flash_photo(light_model):
    """An analytic co-located flash falloff: ``flash="auto"`` gives the model channels close to
    the true flash's (the estimator's own accuracy is tested in test_light)."""
    height, width = 96, 128
    flash = FlashEstimate(x=70.0, y=40.0, height=90.0, confidence=1.0)
    rows, cols = np.mgrid[0:height, 0:width] + 0.5
    r2 = (cols - flash.x) ** 2 + (rows - flash.y) ** 2
    shading = (flash.height**2 / (flash.height**2 + r2)) ** 1.5
    photo = (0.6 * shading[..., None] * np.array([0.8, 0.7, 0.6])).astype(np.float32)
    maps, _ = estimate_maps(light_model, photo, tile=32, overlap=8)
    np.testing.assert_allclose(maps["normal"], _expected_normals(height, width, flash), atol=0.05)
