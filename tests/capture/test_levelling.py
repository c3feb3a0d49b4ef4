"""Levelling the tiles of one photo: offsets solved from the overlaps, blended like the tiles."""

from __future__ import annotations

import json

import numpy as np
import pytest
from onnx_models import contract_json, local_generator, tile_mean_generator

from surfacenet_cli.capture import estimate_maps
from surfacenet_cli.contract import parse_contract
from surfacenet_cli.errors import ModelError
from surfacenet_cli.seams import seam_steps
from surfacenet_cli.session import load_generator
from surfacenet_cli.tiling import (
    blend_tiles,
    iter_tiles,
    offset_field,
    overlap_means,
    plan_tiles,
    solve_offsets,
    tiled_inference,
)


def _smooth(shape: tuple[int, int], sigma: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    f2 = np.fft.fftfreq(shape[0])[:, None] ** 2 + np.fft.fftfreq(shape[1])[None, :] ** 2
    field = np.fft.ifft2(np.fft.fft2(rng.normal(size=shape)) * np.exp(-f2 * (2 * np.pi * sigma) ** 2 / 2)).real
    return (field / field.std())[..., None].astype(np.float32)


def _position(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Extra input channels: the image row and column of every tile pixel (identifies the tile)."""
    shape = (len(rows), len(cols))
    return np.stack([np.broadcast_to(rows[:, None], shape), np.broadcast_to(cols[None, :], shape)]).astype(np.float32)


def _offset_tiler(offsets: dict, seed: int):
    """A fake network: passes the photo channel through and adds a random level per tile."""
    rng = np.random.default_rng(seed)

    def infer(batch: np.ndarray) -> np.ndarray:
        out = batch[:, :1].copy()
        for i, tile in enumerate(batch):
            key = (float(tile[1, 0, 0]), float(tile[2, 0, 0]))
            out[i] += offsets.setdefault(key, rng.normal() * 0.05)
        return out

    return infer


@pytest.mark.parametrize("shape", [(700, 900), (300, 1000)])
def test_offset_levels_are_levelled(shape):
    truth = 0.5 + 0.1 * _smooth(shape, 40, 0)
    grid = plan_tiles(*shape, tile=128, overlap=32, multiple_of=8)
    raw = tiled_inference(truth, grid, _offset_tiler({}, 1), out_channels=1, extra=_position)
    levelled = tiled_inference(truth, grid, _offset_tiler({}, 1), out_channels=1, extra=_position, level=True)
    rmse = lambda x: float(np.sqrt(np.mean((x - truth) ** 2)))  # noqa: E731
    assert rmse(levelled) < 0.25 * rmse(raw)
    assert seam_steps(levelled, grid).ratio < 1.5 < seam_steps(raw, grid).ratio
    assert seam_steps(levelled, grid).ratio == pytest.approx(seam_steps(truth, grid).ratio, rel=0.35)


def test_tiles_that_agree_are_left_alone():
    truth = _smooth((500, 600), 20, 2)
    grid = plan_tiles(500, 600, tile=128, overlap=32, multiple_of=8)
    plain = tiled_inference(truth, grid, lambda b: b * 2.0 + 1.0, out_channels=1)
    levelled = tiled_inference(truth, grid, lambda b: b * 2.0 + 1.0, out_channels=1, level=True)
    np.testing.assert_allclose(levelled, plain, atol=1e-5)


def test_two_tiles_split_their_disagreement():
    # minimise (1 + o_a - o_b)^2 + p (o_a^2 + o_b^2): o_b = -o_a = 1 / (2 + p).
    means = np.full((1, 2, 4, 1), np.nan)
    means[0, 0, 1] = 1.0
    means[0, 1, 0] = 0.0
    for prior in (0.1, 1.0):
        offsets = solve_offsets(means, prior=prior)
        np.testing.assert_allclose(offsets[0, :, 0], [-1 / (2 + prior), 1 / (2 + prior)], rtol=1e-8)


def test_offsets_match_a_dense_solve_and_sum_to_zero():
    rng = np.random.default_rng(3)
    rows, cols, channels, prior = 4, 5, 2, 0.1
    means = rng.normal(size=(rows, cols, 4, channels))
    offsets = solve_offsets(means, prior=prior)
    # The same least squares written out densely: one row per neighbour pair, plus the prior.
    index = np.arange(rows * cols).reshape(rows, cols)
    pairs = [(index[r, c], index[r, c + 1], (r, c, 1), (r, c + 1, 0)) for r in range(rows) for c in range(cols - 1)]
    pairs += [(index[r, c], index[r + 1, c], (r, c, 3), (r + 1, c, 2)) for r in range(rows - 1) for c in range(cols)]
    a = np.zeros((len(pairs) + rows * cols, rows * cols))
    for i, (ka, kb, _, _) in enumerate(pairs):
        a[i, ka], a[i, kb] = 1.0, -1.0
    a[len(pairs):] = np.sqrt(prior) * np.eye(rows * cols)
    for ch in range(channels):
        b = np.zeros(len(a))
        b[: len(pairs)] = [-(means[ma][ch] - means[mb][ch]) for _, _, ma, mb in pairs]
        expected = np.linalg.lstsq(a, b, rcond=None)[0].reshape(rows, cols)
        np.testing.assert_allclose(offsets[..., ch], expected, atol=1e-8)
    np.testing.assert_allclose(offsets.sum(axis=(0, 1)), 0.0, atol=1e-8)


def test_prior_must_be_positive():
    with pytest.raises(ValueError, match="prior"):
        solve_offsets(np.zeros((2, 2, 4, 1)), prior=0.0)


def test_offset_field_is_the_blend_of_constant_tiles():
    grid = plan_tiles(300, 410, tile=96, overlap=32, multiple_of=8)
    offsets = np.random.default_rng(4).normal(size=(len(grid.rows.starts), len(grid.cols.starts), 2))
    expected = blend_tiles({(t.row, t.col): np.broadcast_to(offsets[t.row, t.col][:, None, None],
                                                             (2, *grid.tile_shape)).astype(np.float32)
                            for t in iter_tiles(grid)}, grid)
    out = np.zeros((300, 410, 2), np.float32)
    offset_field(out, grid, offsets, rows_per_step=64)
    np.testing.assert_allclose(out, expected, atol=1e-5)


def test_overlap_means_of_a_pair_cover_the_same_pixels():
    # Tiles cut from one map: each pair's two means are over the same pixels, so they are equal.
    image = _smooth((300, 410), 10, 5)
    grid = plan_tiles(300, 410, tile=96, overlap=32, multiple_of=8)
    seen = {}

    def infer(batch):
        return batch

    tiled_inference(image, grid, infer, out_channels=1)
    for t in iter_tiles(grid):
        from surfacenet_cli.tiling import gather_tile, source_indices

        indices = (source_indices(grid.rows, "reflect"), source_indices(grid.cols, "reflect"))
        seen[(t.row, t.col)] = overlap_means(gather_tile(image, grid, t, indices), grid, t)
    n_rows, n_cols = len(grid.rows.starts), len(grid.cols.starts)
    for r in range(n_rows):
        for c in range(n_cols):
            if c + 1 < n_cols:
                np.testing.assert_allclose(seen[(r, c)][1], seen[(r, c + 1)][0], rtol=1e-6)
            if r + 1 < n_rows:
                np.testing.assert_allclose(seen[(r, c)][3], seen[(r + 1, c)][2], rtol=1e-6)
    assert np.isnan(seen[(0, 0)][0]).all() and np.isnan(seen[(0, 0)][2]).all()


def _photo(shape=(300, 380)) -> np.ndarray:
    """A linear photo whose brightness changes across it, so every tile's mean differs."""
    y, x = np.mgrid[: shape[0], : shape[1]]
    base = 0.2 + 0.6 * (0.5 + 0.5 * np.sin(x / 37.0) * np.cos(y / 29.0))
    return np.stack([base, base ** 1.5, 0.5 * base], axis=-1).astype(np.float32)


def test_capture_levels_a_model_whose_tiles_sit_at_their_own_level(tmp_path):
    generator = load_generator(tile_mean_generator(tmp_path / "m.onnx"))
    raw, grid = estimate_maps(generator, _photo(), level=False)
    levelled, _ = estimate_maps(generator, _photo(), level=True)
    assert grid.count > 4
    for name in ("diffuse", "roughness", "specular"):
        assert seam_steps(levelled[name], grid).ratio < 0.5 * seam_steps(raw[name], grid).ratio
    np.testing.assert_array_equal(levelled["normal"], raw["normal"])  # normals are not levelled


def test_level_can_pick_channels():
    truth = np.concatenate([0.5 + 0.1 * _smooth((400, 500), 40, 0)] * 2, axis=-1)
    grid = plan_tiles(400, 500, tile=128, overlap=32, multiple_of=8)

    def run(level):
        offsets = {}
        infer = _offset_tiler(offsets, 1)
        return tiled_inference(truth, grid, lambda b: np.concatenate([infer(b[:, [0, 2, 3]]), infer(b[:, [1, 2, 3]])],
                                                                     axis=1),
                               out_channels=2, extra=_position, level=level)

    raw, both, first = run(False), run(True), run([0])
    np.testing.assert_allclose(first[..., 0], both[..., 0], atol=1e-6)
    np.testing.assert_array_equal(first[..., 1], raw[..., 1])


def test_capture_follows_the_models_advice(tmp_path):
    advised = load_generator(tile_mean_generator(tmp_path / "a.onnx",
                                                 metadata=contract_json(map_range=(0.0, 1.0), level=True)))
    plain = load_generator(tile_mean_generator(tmp_path / "p.onnx"))
    assert advised.contract.tile_level and not plain.contract.tile_level
    default, _ = estimate_maps(advised, _photo())
    on, _ = estimate_maps(advised, _photo(), level=True)
    off, _ = estimate_maps(advised, _photo(), level=False)
    np.testing.assert_array_equal(default["roughness"], on["roughness"])
    assert not np.array_equal(default["roughness"], off["roughness"])
    np.testing.assert_array_equal(estimate_maps(plain, _photo())[0]["roughness"],
                                  estimate_maps(plain, _photo(), level=False)[0]["roughness"])


def test_a_per_pixel_model_is_unchanged_by_levelling(tmp_path):
    generator = load_generator(local_generator(tmp_path / "l.onnx"))
    plain, _ = estimate_maps(generator, _photo(), level=False)
    levelled, _ = estimate_maps(generator, _photo(), level=True)
    for name in plain:
        np.testing.assert_allclose(levelled[name], plain[name], atol=2e-5)


def test_contract_level_round_trips_and_is_checked():
    doc = json.loads(contract_json(level=True))
    assert doc["tile"]["level"] is True
    assert parse_contract(json.dumps(doc)).tile_level is True
    assert "level" not in json.loads(contract_json())["tile"]  # absent unless advised
    assert parse_contract(contract_json()).tile_level is False
    doc["tile"]["level"] = "yes"
    with pytest.raises(ModelError, match="tile level"):
        parse_contract(json.dumps(doc))
