"""Tiling: partition of unity, exact agreement with whole-image inference, seams, wrap-around."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from onnx_models import blur_generator, circular_box_blur, local_generator, local_reference

from surfacenet_cli.session import load_generator
from surfacenet_cli.tiling import (
    axis_weights,
    blend_tiles,
    iter_tiles,
    plan_axis,
    plan_tiles,
    source_indices,
    tiled_inference,
)


def _axis_sum(axis) -> np.ndarray:
    total = np.zeros(axis.padded)
    for weights, start in zip(axis_weights(axis), axis.starts, strict=True):
        total[start: start + axis.tile] += weights
    return total


@settings(max_examples=300, deadline=None)
@given(
    length=st.integers(1, 3000),
    tile=st.integers(8, 300),
    overlap_frac=st.floats(0.0, 0.5),
    multiple_of=st.sampled_from([1, 2, 8, 16, 32]),
)
def test_axis_plan_is_a_partition_of_unity(length, tile, overlap_frac, multiple_of):
    tile = max(tile, multiple_of)
    overlap = int(overlap_frac * (tile // multiple_of * multiple_of))
    axis = plan_axis(length, tile=tile, overlap=overlap, multiple_of=multiple_of)
    # Weights sum to 1 at every padded position, hence inside the image.
    np.testing.assert_allclose(_axis_sum(axis), 1.0, rtol=0, atol=1e-12)
    assert axis.tile % multiple_of == 0
    assert axis.before >= axis.band and axis.after >= axis.band
    assert axis.starts[-1] + axis.tile == axis.padded
    strides = np.diff(axis.starts)
    assert np.all(strides == axis.tile - overlap)
    if len(axis.starts) > 1:
        assert axis.tile <= -(-tile // multiple_of) * multiple_of
        # Fewest tiles: one fewer tile of the maximal size could not cover image + context.
        max_tile = -(-tile // multiple_of) * multiple_of
        n = len(axis.starts)
        assert (n - 1) * max_tile - (n - 2) * overlap < length + 2 * axis.band
    else:
        assert axis.tile - (length + 2 * axis.band) < multiple_of
    weights = axis_weights(axis)
    assert weights.min() >= 0.0 and weights.max() <= 1.0


@settings(max_examples=60, deadline=None)
@given(
    height=st.integers(1, 200),
    width=st.integers(1, 200),
    tile=st.integers(16, 64),
    overlap=st.integers(0, 8),
    seamless=st.booleans(),
)
def test_blending_constant_tiles_gives_ones(height, width, tile, overlap, seamless):
    grid = plan_tiles(height, width, tile=tile, overlap=overlap, multiple_of=8, seamless=seamless)
    tiles = {(t.row, t.col): np.ones((2, *grid.tile_shape), np.float32) for t in iter_tiles(grid)}
    out = blend_tiles(tiles, grid)
    assert out.shape == (height, width, 2)
    np.testing.assert_allclose(out, 1.0, rtol=0, atol=1e-6)


def test_small_images_do_not_explode_into_many_tiles():
    assert plan_tiles(256, 256, tile=256, overlap=64, multiple_of=8).count == 1
    assert plan_tiles(1, 1, tile=256, overlap=64, multiple_of=8).count == 1
    grid = plan_tiles(2048, 2048, tile=256, overlap=64, multiple_of=8)
    # 2048 + context at stride 192 needs 11 tiles per side; DeepBump-style padding would need many more.
    assert grid.count == 11 * 11
    assert grid.tile_shape[0] <= 256


@pytest.mark.parametrize("tile, overlap", [(64, 33), (16, 9)])
def test_overlap_over_half_a_tile_is_rejected(tile, overlap):
    with pytest.raises(ValueError, match="at most half"):
        plan_tiles(100, 100, tile=tile, overlap=overlap)


def test_source_indices_reflect_and_wrap():
    axis = plan_axis(5, tile=8, overlap=0, multiple_of=8)  # no context band: pads only to reach 8
    assert axis.padded == 8
    assert source_indices(axis, "reflect").tolist() == [1, 0, 1, 2, 3, 4, 3, 2]
    assert source_indices(axis, "wrap").tolist() == [4, 0, 1, 2, 3, 4, 0, 1]
    one = plan_axis(1, tile=8, overlap=4)
    assert set(source_indices(one, "reflect").tolist()) == {0}


def _pixelwise(batch: np.ndarray) -> np.ndarray:
    # A purely local "network": 3 -> 4 channels, nonlinear.
    r, g, b = batch[:, 0], batch[:, 1], batch[:, 2]
    return np.stack([r * g, np.sin(3 * b), r - b, g**2], axis=1)


@pytest.mark.parametrize("shape", [(1, 1), (1, 37), (37, 1), (5, 3), (31, 97), (130, 64), (201, 203)])
@pytest.mark.parametrize("seamless", [False, True])
def test_local_function_tiled_equals_whole_image(shape, seamless):
    rng = np.random.default_rng(sum(shape))
    image = rng.uniform(-1, 1, size=(*shape, 3)).astype(np.float32)
    grid = plan_tiles(*shape, tile=32, overlap=12, multiple_of=8, seamless=seamless)
    calls = []

    def infer(batch):
        calls.append(batch.shape[0])
        return _pixelwise(batch)

    progress = []
    out = tiled_inference(image, grid, infer, out_channels=4, batch=3,
                          on_tile=lambda done, total: progress.append((done, total)))
    expected = _pixelwise(image.transpose(2, 0, 1)[None].astype(np.float64))[0].transpose(1, 2, 0)
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-5)
    assert max(calls) <= 3 and sum(calls) == grid.count
    assert progress[-1] == (grid.count, grid.count)
    assert [d for d, _ in progress] == sorted(d for d, _ in progress)


def test_onnx_local_network_tiled_equals_reference(tmp_path):
    generator = load_generator(local_generator(tmp_path / "local.onnx"), threads=1)
    rng = np.random.default_rng(0)
    image = rng.uniform(-1, 1, size=(150, 91, 3)).astype(np.float32)
    grid = plan_tiles(150, 91, tile=48, overlap=16, multiple_of=8)
    assert grid.count > 4
    out = tiled_inference(image, grid, generator.infer, out_channels=10, batch=4)
    np.testing.assert_allclose(out, local_reference(image), rtol=0, atol=1e-4)


@pytest.mark.parametrize("kernel, overlap", [(3, 8), (5, 8), (5, 16)])
def test_receptive_field_within_band_matches_whole_image_away_from_border(tmp_path, kernel, overlap):
    generator = load_generator(blur_generator(tmp_path / "blur.onnx", kernel), threads=1)
    rng = np.random.default_rng(kernel)
    h, w = 77, 120
    image = rng.uniform(-1, 1, size=(h, w, 3)).astype(np.float32)
    grid = plan_tiles(h, w, tile=32, overlap=overlap, multiple_of=8)
    assert grid.count >= 9 and grid.rows.band >= kernel // 2
    out = tiled_inference(image, grid, generator.infer, out_channels=10, batch=2)
    whole = generator.infer(image.transpose(2, 0, 1)[None].copy())[0].transpose(1, 2, 0)
    r = kernel // 2
    # The whole-image run zero-pads at the image border and the tiled one reflects, so only the
    # r outermost pixels may differ; tile seams must not show anywhere.
    np.testing.assert_allclose(out[r:-r, r:-r], whole[r:-r, r:-r], rtol=0, atol=1e-5)


def test_constant_input_gives_constant_output_without_seams(tmp_path):
    generator = load_generator(blur_generator(tmp_path / "blur.onnx", 5), threads=1)
    image = np.full((90, 140, 3), (0.3, -0.2, 0.7), np.float32)
    grid = plan_tiles(90, 140, tile=32, overlap=8, multiple_of=8)
    out = tiled_inference(image, grid, generator.infer, out_channels=10, batch=5)
    expected = np.array([(0.3, -0.2, 0.7)[o % 3] for o in range(10)], np.float32)
    np.testing.assert_allclose(out, np.broadcast_to(expected, out.shape), rtol=0, atol=1e-6)


@pytest.mark.parametrize("shape", [(64, 64), (50, 83), (9, 40)])
def test_seamless_equals_circular_convolution(tmp_path, shape):
    kernel = 3
    generator = load_generator(blur_generator(tmp_path / "blur.onnx", kernel), threads=1)
    rng = np.random.default_rng(shape[0])
    image = rng.uniform(-1, 1, size=(*shape, 3)).astype(np.float32)
    grid = plan_tiles(*shape, tile=32, overlap=8, multiple_of=8, seamless=True)
    out = tiled_inference(image, grid, generator.infer, out_channels=10, batch=4)
    expected = circular_box_blur(image, kernel)
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-5)
    # Hence the map tiles: across the wrap-around edge it continues like anywhere inside.
    wrapped = np.concatenate([out, out], axis=1)
    inner = np.abs(np.diff(wrapped, axis=1)).max()
    across = np.abs(out[:, 0] - out[:, -1]).max()
    assert across <= inner + 1e-6


def test_non_seamless_reflects_at_the_border(tmp_path):
    # Reflect padding: the border pixel of a blur sees its mirrored neighbours, not zeros.
    generator = load_generator(blur_generator(tmp_path / "blur.onnx", 3), threads=1)
    image = np.random.default_rng(3).uniform(-1, 1, size=(20, 30, 3)).astype(np.float32)
    grid = plan_tiles(20, 30, tile=16, overlap=8, multiple_of=8)
    out = tiled_inference(image, grid, generator.infer, out_channels=10)
    padded = np.pad(image.astype(np.float64), ((1, 1), (1, 1), (0, 0)), mode="reflect")
    expected = sum(padded[dy: dy + 20, dx: dx + 30] for dy in range(3) for dx in range(3)) / 9
    np.testing.assert_allclose(out[..., :3], expected, rtol=0, atol=1e-5)


def test_inference_shape_mismatch_is_reported():
    grid = plan_tiles(10, 10, tile=16, overlap=0)
    with pytest.raises(ValueError, match="expected"):
        tiled_inference(np.zeros((10, 10, 3), np.float32), grid, lambda b: b[:, :2], out_channels=4)


@pytest.mark.parametrize("seamless", [False, True])
def test_extra_channels_are_the_stacked_channels_of_each_tile(seamless):
    """Channels computed per tile from the pixel indices (``extra``) reach ``infer`` exactly as
    the same fields stacked with the photo would, padding (reflect or wrap) included."""
    rng = np.random.default_rng(5)
    height, width = 45, 70
    image = rng.uniform(0, 1, (height, width, 3)).astype(np.float32)
    fields = np.stack(np.meshgrid(np.arange(height) * 1.5, np.arange(width) * -0.25, indexing="ij"), -1)
    stacked = np.concatenate([image, fields.astype(np.float32)], -1)
    grid = plan_tiles(height, width, tile=32, overlap=8, seamless=seamless)
    assert grid.rows.before > 0 and grid.count > 4

    def recorder(seen):
        def infer(batch):
            seen.append(batch.copy())
            return batch[:, :2] * 0
        return infer

    def extra(rows, cols):
        return np.stack(np.meshgrid(rows * 1.5, cols * -0.25, indexing="ij")).astype(np.float32)

    want, got = [], []
    tiled_inference(stacked, grid, recorder(want), out_channels=2, batch=3)
    tiled_inference(image, grid, recorder(got), out_channels=2, batch=3, extra=extra)
    assert len(got) == len(want)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)


def test_extra_channels_of_the_wrong_shape_are_refused():
    grid = plan_tiles(20, 20, tile=16, overlap=4)
    image = np.zeros((20, 20, 3), np.float32)
    with pytest.raises(ValueError, match="extra channels have shape"):
        tiled_inference(image, grid, lambda b: b[:, :1], out_channels=1,
                        extra=lambda rows, cols: np.zeros((1, rows.size, cols.size + 1), np.float32))
