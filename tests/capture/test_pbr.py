"""surfacenet_cli.pbr: metal/rough <-> diffuse/specular and ORM packing."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from surfacenet_cli.pbr import (
    DIELECTRIC_F0,
    diffuse_specular_to_metal_rough,
    metal_rough_to_diffuse_specular,
    pack_orm,
)

LUMA = np.array([0.2126, 0.7152, 0.0722])
#: Round-trip tolerance on base colour and metalness (both in [0, 1]), float64 and float32: set by
#: the 1e-6 dielectric tolerance on the specular luminance over (L(b) - 0.04) >= 0.01.
ROUND_TRIP_ATOL = 1e-4

unit = st.floats(0.0, 1.0, allow_nan=False)


@st.composite
def metal_rough_pixels(draw):
    """``(basecolor (N, 3), metallic (N, 1))`` where the forward model is invertible: metallic 0,
    or a base colour whose luminance is at least 0.05 (darker metals are ambiguous, see pbr)."""
    n = draw(st.integers(1, 16))
    base = np.array([[draw(unit) for _ in range(3)] for _ in range(n)])
    metal = np.array([[draw(st.one_of(st.just(0.0), st.just(1.0), unit))] for _ in range(n)])
    dark = base @ LUMA < 0.05
    metal[dark] = 0.0
    return base, metal


def forward_float64(base: np.ndarray, metal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The brief's formulas, written out independently of pbr."""
    return base * (1 - metal), 0.04 * (1 - metal) + base * metal


@settings(max_examples=200, deadline=None)
@given(metal_rough_pixels(), st.sampled_from([np.float64, np.float32]))
def test_round_trip_metal_rough_to_diffuse_specular_and_back(pixels, dtype):
    base, metal = pixels
    diffuse, specular = forward_float64(base, metal)
    got_base, got_metal = diffuse_specular_to_metal_rough(diffuse.astype(dtype), specular.astype(dtype))
    assert got_base.dtype == dtype and got_metal.dtype == dtype
    assert got_base.shape == base.shape and got_metal.shape == metal.shape
    np.testing.assert_allclose(got_metal, metal, atol=ROUND_TRIP_ATOL)
    np.testing.assert_allclose(got_base, base, atol=ROUND_TRIP_ATOL)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(unit, unit, unit), min_size=1, max_size=16))
def test_dielectric_f0_gives_metallic_zero_and_basecolor_diffuse(colours):
    """F0 = 0.04 everywhere, any diffuse (dark ones too, where another exact root exists)."""
    diffuse = np.array(colours, np.float32)
    specular = np.full_like(diffuse, 0.04)
    base, metal = diffuse_specular_to_metal_rough(diffuse, specular)
    assert np.all(metal == 0.0)
    np.testing.assert_allclose(base, diffuse, atol=1e-6)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(unit, unit, unit), min_size=1, max_size=16))
def test_black_diffuse_is_pure_metal_with_basecolor_f0(colours):
    specular = np.array(colours, np.float64)
    specular = specular[specular @ LUMA > 0.04 + 1e-4]  # at or below 0.04 the pixel is a dielectric
    if not len(specular):
        specular = np.array([[0.9, 0.6, 0.3]])
    base, metal = diffuse_specular_to_metal_rough(np.zeros_like(specular), specular)
    np.testing.assert_allclose(metal, 1.0, atol=1e-9)
    np.testing.assert_allclose(base, specular, atol=1e-9)


def test_hand_computed_half_metal():
    # b = (0.6, 0.6, 0.6), m = 0.5: d = 0.3, s = 0.02 + 0.3 = 0.32. Luminance quadratic:
    # 0.04 m^2 + (0.3 + 0.32 - 0.08) m + (0.04 - 0.32) = 0.04 m^2 + 0.54 m - 0.28 = 0 -> m = 0.5.
    base, metal = diffuse_specular_to_metal_rough(np.array([[0.3, 0.3, 0.3]]), np.array([[0.32, 0.32, 0.32]]))
    np.testing.assert_allclose(metal, [[0.5]], atol=1e-12)
    np.testing.assert_allclose(base, [[0.6, 0.6, 0.6]], atol=1e-12)


def test_off_manifold_inputs_stay_in_range():
    rng = np.random.default_rng(0)
    diffuse = rng.uniform(-0.5, 1.5, (64, 64, 3)).astype(np.float32)  # also out of range: clipped
    specular = rng.uniform(-0.5, 1.5, (64, 64, 3)).astype(np.float32)
    base, metal = diffuse_specular_to_metal_rough(diffuse, specular)
    assert base.shape == (64, 64, 3) and metal.shape == (64, 64, 1)
    assert np.all(np.isfinite(base)) and np.all(np.isfinite(metal))
    assert base.min() >= 0 and base.max() <= 1 and metal.min() >= 0 and metal.max() <= 1
    # Off the manifold the result still keeps both luminances wherever the base colour was not
    # clipped: m solves the luminance quadratic, and both base colour formulas then have the
    # luminance D / (1 - m), so the blend does too.
    d, s = metal_rough_to_diffuse_specular(base.astype(np.float64), metal.astype(np.float64))
    kept = (metal[..., 0] > 0) & (metal[..., 0] < 1) & np.all((base > 0) & (base < 1), axis=-1)
    assert kept.sum() > 100
    np.testing.assert_allclose((d @ LUMA)[kept], (np.clip(diffuse, 0, 1) @ LUMA)[kept], atol=1e-5)
    np.testing.assert_allclose((s @ LUMA)[kept], (np.clip(specular, 0, 1) @ LUMA)[kept], atol=1e-5)


def test_forward_hand_computed_and_broadcast():
    base = np.array([[[0.8, 0.4, 0.2], [0.5, 0.5, 0.5]]], np.float32)
    diffuse, specular = metal_rough_to_diffuse_specular(base, np.array([[[1.0], [0.25]]], np.float32))
    np.testing.assert_allclose(diffuse[0, 0], [0, 0, 0], atol=1e-7)
    np.testing.assert_allclose(specular[0, 0], [0.8, 0.4, 0.2], atol=1e-7)
    np.testing.assert_allclose(diffuse[0, 1], [0.375] * 3, atol=1e-7)  # 0.5 * 0.75
    np.testing.assert_allclose(specular[0, 1], [0.155] * 3, atol=1e-7)  # 0.04 * 0.75 + 0.5 * 0.25
    d0, s0 = metal_rough_to_diffuse_specular(base, 0.0)  # a scalar metalness
    np.testing.assert_allclose(d0, base)
    np.testing.assert_allclose(s0, np.full_like(base, DIELECTRIC_F0))
    assert d0.dtype == np.float32 and s0.shape == base.shape


def test_inverse_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        diffuse_specular_to_metal_rough(np.zeros((4, 4, 3)), np.zeros((4, 4, 1)))


def test_orm_channel_order():
    rough = np.array([[[0.25], [0.75]]], np.float32)
    metal = np.array([[[1.0], [0.5]]], np.float32)
    orm = pack_orm(rough, metal)
    assert orm.shape == (1, 2, 3) and orm.dtype == np.float32
    np.testing.assert_array_equal(orm[..., 0], 1.0)  # R: occlusion, not estimated
    np.testing.assert_array_equal(orm[..., 1:2], rough)  # G: roughness
    np.testing.assert_array_equal(orm[..., 2:3], metal)  # B: metallic
    np.testing.assert_array_equal(pack_orm(rough, metal, occlusion=0.5)[..., 0], 0.5)
    with pytest.raises(ValueError, match="roughness and metallic"):
        pack_orm(rough, metal[..., 0])
