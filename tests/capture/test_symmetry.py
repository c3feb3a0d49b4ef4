"""Flip averaging (surfacenet_cli.symmetry): the transforms, their inverses on maps and normals."""

from __future__ import annotations

import numpy as np
import pytest
from onnx_models import local_generator

from surfacenet_cli.capture import estimate_maps
from surfacenet_cli.errors import InputError
from surfacenet_cli.session import load_generator
from surfacenet_cli.symmetry import FLIP_COUNTS, apply, flip_averaged, symmetries, undo

NORMAL = slice(1, 4)  # test layout: (roughness, nx, ny, nz, colour r)


def _equivariant_infer(batch: np.ndarray) -> np.ndarray:
    """Maps that follow the image exactly: a per-pixel value, and the normal of the height field
    ``h = channel 0`` in the OpenGL frame (x right = columns, y up = minus rows), float64."""
    h = batch[:, 0].astype(np.float64)
    d_row, d_col = np.gradient(h, axis=(1, 2))
    normal = np.stack([-d_col, d_row, np.ones_like(h)], 1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    return np.concatenate([batch[:, 1:2] ** 2, normal, batch[:, 2:3]], 1).astype(np.float32)


@pytest.mark.parametrize("count", FLIP_COUNTS)
def test_an_equivariant_model_is_unchanged_by_averaging(count):
    """If the transforms' inverses (pixels, normal signs, the transpose's swap) are right, a model
    that already follows the image is a fixed point of the average; a wrong sign or swap is not."""
    batch = np.random.default_rng(0).uniform(0, 1, (2, 3, 12, 20)).astype(np.float32)
    expected = _equivariant_infer(batch)
    np.testing.assert_allclose(flip_averaged(_equivariant_infer, count, NORMAL)(batch), expected, atol=1e-6)


def test_a_wrong_normal_frame_is_not_a_fixed_point():
    """The fixed-point test above can fail: with y down (DirectX) normals the flips still undo
    correctly, but the transpose's (n_x, n_y) -> (-n_y, -n_x) does not, so 8 copies disagree."""
    def y_down(batch):
        out = _equivariant_infer(batch)
        out[:, 2] *= -1
        return out

    batch = np.random.default_rng(1).uniform(0, 1, (1, 3, 16, 16)).astype(np.float32)
    averaged = flip_averaged(y_down, 8, NORMAL)(batch)
    assert np.abs(averaged[:, 1:3] - y_down(batch)[:, 1:3]).max() > 0.05


def test_apply_then_undo_is_the_identity_on_grids_of_any_shape():
    x = np.random.default_rng(2).normal(size=(2, 5, 7, 11)).astype(np.float32)
    for sym in symmetries(8):
        moved = apply(x, sym)
        assert moved.shape == ((2, 5, 11, 7) if sym.transpose else x.shape)
        np.testing.assert_array_equal(undo(moved, sym, None), x)


def test_averaging_cancels_what_does_not_follow_the_image():
    """A map equal to the column index (a model that ignores the image) averages, over the
    identity and the horizontal flip, to the mean column: (W - 1) / 2 everywhere."""
    def column_index(batch):
        b, _, h, w = batch.shape
        return np.broadcast_to(np.arange(w, dtype=np.float32), (b, 1, h, w)).copy()

    out = flip_averaged(column_index, 2, None)(np.zeros((1, 3, 4, 9), np.float32))
    np.testing.assert_allclose(out, 4.0)


def test_four_flips_of_a_per_pixel_model_keep_its_maps_and_flatten_its_normals(tmp_path):
    """The per-pixel test model follows any flip in its scalar maps but gives a fixed normal per
    colour; averaged over the 4 flips its n_x and n_y cancel, leaving (0, 0, ±1) (its z sign)."""
    generator = load_generator(local_generator(tmp_path / "m.onnx"), threads=1)
    linear = np.random.default_rng(3).uniform(0, 1, size=(40, 56, 3)).astype(np.float32)
    plain, _ = estimate_maps(generator, linear.copy(), tile=32, overlap=8)
    averaged, _ = estimate_maps(generator, linear.copy(), tile=32, overlap=8, flips=4)
    for name in ("diffuse", "roughness", "specular"):
        np.testing.assert_allclose(averaged[name], plain[name], atol=1e-5)
    expected = np.zeros_like(plain["normal"])
    expected[..., 2] = np.sign(plain["normal"][..., 2])
    np.testing.assert_allclose(averaged["normal"], expected, atol=1e-5)


def test_bad_flip_counts_are_refused(tmp_path):
    with pytest.raises(ValueError, match="one of 1, 2, 4, 8"):
        symmetries(3)
    generator = load_generator(local_generator(tmp_path / "m.onnx"), threads=1)
    with pytest.raises(InputError, match="flips must be one of"):
        estimate_maps(generator, np.zeros((16, 16, 3), np.float32), tile=16, overlap=0, flips=6)
