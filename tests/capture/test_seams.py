"""The tile-seam blockiness statistic: ~1 without a grid, large with per-tile levels, hand-checked steps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from surfacenet_cli.seams import seam_centres, seam_steps
from surfacenet_cli.tiling import blend_tiles, iter_tiles, plan_tiles, source_indices


def _smooth(shape: tuple[int, int], sigma: float, seed: int) -> np.ndarray:
    """Gaussian-filtered white noise (periodic, by FFT), unit standard deviation: ``(H, W, 1)``."""
    rng = np.random.default_rng(seed)
    f2 = np.fft.fftfreq(shape[0])[:, None] ** 2 + np.fft.fftfreq(shape[1])[None, :] ** 2
    field = np.fft.ifft2(np.fft.fft2(rng.normal(size=shape)) * np.exp(-f2 * (2 * np.pi * sigma) ** 2 / 2)).real
    return (field / field.std())[..., None]


def _tiled(image: np.ndarray, grid, offsets: np.ndarray | None = None) -> np.ndarray:
    """``image`` cut into the grid's tiles, each shifted by its offset, and blended as capture does."""
    rows, cols = source_indices(grid.rows, grid.pad_mode), source_indices(grid.cols, grid.pad_mode)
    tiles = {}
    for t in iter_tiles(grid):
        values = image[np.ix_(rows[t.y: t.y + grid.rows.tile], cols[t.x: t.x + grid.cols.tile])]
        values = values.transpose(2, 0, 1).astype(np.float32)
        tiles[(t.row, t.col)] = values + (0.0 if offsets is None else offsets[t.row, t.col])
    return blend_tiles(tiles, grid)


GRID = plan_tiles(1000, 1100, tile=128, overlap=32, multiple_of=8)


def test_seam_centres_are_where_the_cross_fade_is_half_way():
    # Blend tile 0 = 0 and tile 1 = 1 along one axis: the result crosses 0.5 at the seam centre.
    grid = plan_tiles(8, 300, tile=128, overlap=32, multiple_of=8)
    tiles = {(t.row, t.col): np.full((1, *grid.tile_shape), float(t.col), np.float32) for t in iter_tiles(grid)}
    row = blend_tiles(tiles, grid)[0, :, 0]
    (centre, *_) = seam_centres(grid.cols)
    c = int(centre)
    assert centre == c  # an even overlap: the centre is a pixel edge
    assert row[c - 1] < 0.5 < row[c]
    np.testing.assert_allclose(row[c - 1] + row[c], 1.0, atol=1e-6)  # symmetric about the edge


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_smooth_map_has_no_grid(seed):
    result = seam_steps(_smooth((1000, 1100), 40, seed), GRID)
    assert 0.75 < result.ratio < 1.33
    assert result.seams > 100 and result.controls > 100


@pytest.mark.parametrize("seed", [0, 1])
def test_noise_has_no_grid(seed):
    noise = np.random.default_rng(seed).normal(size=(1000, 1100, 3))
    assert 0.85 < seam_steps(noise, GRID).ratio < 1.18


def test_blending_a_smooth_map_through_tiles_changes_nothing():
    smooth = _smooth((1000, 1100), 40, 3)
    assert seam_steps(_tiled(smooth, GRID), GRID).ratio == pytest.approx(seam_steps(smooth, GRID).ratio, rel=1e-4)


def test_a_level_per_tile_is_a_grid():
    smooth = _smooth((1000, 1100), 40, 4) * 0.1
    offsets = np.random.default_rng(5).normal(size=(len(GRID.rows.starts), len(GRID.cols.starts))) * 0.05
    plain, gridded = seam_steps(smooth, GRID), seam_steps(_tiled(smooth, GRID, offsets), GRID)
    assert gridded.ratio > 3 * plain.ratio
    assert gridded.control == pytest.approx(plain.control, rel=1e-4)  # tile middles are untouched


def test_a_linear_ramp_steps_nowhere():
    y, x = np.mgrid[:1000, :1100]
    result = seam_steps((0.001 * x + 0.0005 * y)[..., None], GRID)
    assert result.seam < 1e-9 and result.control < 1e-9


def test_one_raised_tile_steps_by_its_offset_on_its_four_sides():
    # A zero map with one interior tile raised by delta: its four seam segments step by delta,
    # every other segment and every control by 0.
    delta = 0.25
    offsets = np.zeros((len(GRID.rows.starts), len(GRID.cols.starts)))
    offsets[4, 5] = delta
    result = seam_steps(_tiled(np.zeros((1000, 1100, 1)), GRID, offsets), GRID)
    assert result.control == pytest.approx(0.0, abs=1e-7)
    assert result.seam == pytest.approx(4 * delta / result.seams, rel=1e-5)
    assert math.isinf(result.ratio)


def test_channels_add_up():
    smooth = _smooth((1000, 1100), 40, 6)
    one = seam_steps(smooth, GRID)
    two = seam_steps(np.concatenate([smooth, 2 * smooth], axis=-1), GRID)
    assert two.seam == pytest.approx(3 * one.seam) and two.ratio == pytest.approx(one.ratio)


def test_a_2d_map_is_one_channel():
    smooth = _smooth((1000, 1100), 40, 7)
    assert seam_steps(smooth[..., 0], GRID) == seam_steps(smooth, GRID)


def test_one_tile_has_no_seam():
    grid = plan_tiles(100, 100, tile=128, overlap=32, multiple_of=8)
    result = seam_steps(np.zeros((100, 100)), grid)
    assert math.isnan(result.ratio) and result.seams == 0


def test_wrong_size_raises():
    with pytest.raises(ValueError, match="planned for"):
        seam_steps(np.zeros((999, 1100)), GRID)
