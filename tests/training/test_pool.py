"""The real-material pool: converters, convention checks, perceptual-hash dedupe, pbr folders."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from surfacenet_cli.training import pool
from surfacenet_cli.training.materials import find_materials, green_contradicts_height, load_material

# ------------------------------------------------------------------------------ converters


def test_flip_green_changes_only_green_and_is_its_own_inverse():
    rng = np.random.default_rng(0)
    stored = rng.random((4, 5, 3), dtype=np.float32)
    flipped = pool.flip_green(stored)
    np.testing.assert_allclose(flipped[..., 1], 1.0 - stored[..., 1], atol=1e-7)
    np.testing.assert_array_equal(flipped[..., [0, 2]], stored[..., [0, 2]])
    np.testing.assert_allclose(pool.flip_green(flipped), stored, atol=1e-7)
    # Decoded, a DirectX map's y is minus the OpenGL one's.
    np.testing.assert_allclose(pool.decode_normal(flipped)[..., 1], -pool.decode_normal(stored)[..., 1], atol=1e-6)
    with pytest.raises(ValueError, match="normal map"):
        pool.flip_green(np.zeros((4, 4, 1)))


def test_flip_green_on_a_known_bump():
    # A DirectX map of a bump whose right/top side faces up-right: stored green below 0.5 means
    # +Y (image up) in OpenGL after the flip.
    stored = np.array([[[0.5, 0.25, 1.0]]], dtype=np.float32)  # DirectX: y = -0.5 (DX +Y is down)
    gl = pool.decode_normal(pool.flip_green(stored))
    assert gl[0, 0, 1] > 0.4


def test_gloss_to_roughness_hand_values():
    np.testing.assert_allclose(pool.gloss_to_roughness(np.array([0.0, 0.25, 1.0, 1.2])), [1.0, 0.75, 0.0, 0.0])


@pytest.mark.parametrize(("exponent", "expected"), [
    (0.0, 1.0),                      # alpha = 1
    (2.0, 0.5 ** 0.25),              # alpha = sqrt(1/2)
    (32.0, (2.0 / 34.0) ** 0.25),    # Red Eclipse's world shaders: 0.4925
    (15.0, (2.0 / 17.0) ** 0.25),    # 0 A.D.'s terrains: 0.5857
    (2046.0, (2.0 / 2048.0) ** 0.25),
])
def test_exponent_to_roughness_hand_values(exponent, expected):
    r = float(pool.exponent_to_roughness(exponent))
    assert r == pytest.approx(expected, rel=1e-6)
    # GGX alpha = r^2 is the Beckmann-Phong width sqrt(2 / (n + 2)).
    assert r * r == pytest.approx(math.sqrt(2.0 / (exponent + 2.0)), rel=1e-6)


def test_exponent_to_roughness_decreases_and_rejects_negatives():
    r = pool.exponent_to_roughness(np.array([1.0, 10.0, 100.0, 1000.0]))
    assert np.all(np.diff(r) < 0)
    with pytest.raises(ValueError):
        pool.exponent_to_roughness(-1.0)


def test_stk_gloss_to_roughness_uses_the_exponent_two_to_the_ten_g_plus_one():
    g = np.array([0.0, 0.5, 1.0])
    expected = [(2.0 / 4.0) ** 0.25, (2.0 / 66.0) ** 0.25, (2.0 / 2050.0) ** 0.25]  # n = 2, 64, 2048
    np.testing.assert_allclose(pool.stk_gloss_to_roughness(g), expected, rtol=1e-6)
    # More gloss is always smoother; not the same as reading gloss as 1 - roughness.
    assert float(pool.stk_gloss_to_roughness(0.5)) != pytest.approx(0.5, abs=0.02)


def test_unpack_channel():
    packed = np.stack([np.full((2, 3), 0.1), np.full((2, 3), 0.6), np.full((2, 3), 0.9)], axis=-1)
    np.testing.assert_allclose(pool.unpack_channel(packed, "g"), np.full((2, 3, 1), 0.6))
    np.testing.assert_allclose(pool.unpack_channel(packed, 2), np.full((2, 3, 1), 0.9))
    grey = np.full((2, 3, 1), 0.3)
    np.testing.assert_allclose(pool.unpack_channel(grey, "b"), grey)
    with pytest.raises(ValueError, match="channel"):
        pool.unpack_channel(packed, "a")


# ----------------------------------------------------------------------------------- checks


def _height(size: int = 96, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A tileable height field and its exact slopes (d/dx along columns, d/drow down rows)."""
    rng = np.random.default_rng(seed)
    row, col = np.mgrid[0:size, 0:size].astype(np.float64)
    h = np.zeros((size, size))
    dx = np.zeros_like(h)
    drow = np.zeros_like(h)
    for _ in range(6):
        kx, ky = rng.integers(1, 6, size=2)
        phase, amp = rng.random() * 2 * np.pi, rng.random() * 3
        arg = 2 * np.pi * (kx * col + ky * row) / size + phase
        h += amp * np.sin(arg)
        dx += amp * np.cos(arg) * 2 * np.pi * kx / size
        drow += amp * np.cos(arg) * 2 * np.pi * ky / size
    return h, dx, drow


def _opengl_normals(dx: np.ndarray, drow: np.ndarray) -> np.ndarray:
    # +Y up the image: n ~ (-dh/dx, -dh/dy_up, 1) = (-dh/dx, +dh/drow, 1).
    n = np.stack([-dx, drow, np.ones_like(dx)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def test_integrability_tells_the_green_sign_of_a_height_field():
    h, dx, drow = _height()
    gl = _opengl_normals(dx, drow)
    dx_normals = gl * np.array([1.0, -1.0, 1.0])
    assert pool.integrability_ratio(gl) > 3.0
    assert pool.integrability_ratio(dx_normals) < 1 / 3.0
    # It agrees with the height-based check of the loaders.
    assert not green_contradicts_height(gl, h)
    assert green_contradicts_height(dx_normals, h)


def test_slope_correlations_give_the_absolute_sign():
    h, dx, drow = _height()
    gl = _opengl_normals(dx, drow)
    cx, cy = pool.slope_correlations(gl, h)
    assert cx > 0.9 and cy > 0.9
    cx, cy = pool.slope_correlations(gl * np.array([1.0, -1.0, 1.0]), h)  # wrong green sign
    assert cx > 0.9 and cy < -0.9
    cx, cy = pool.slope_correlations(gl, -h[..., None])  # a depth map: both negative
    assert cx < -0.9 and cy < -0.9
    with pytest.raises(ValueError, match="sizes differ"):
        pool.slope_correlations(gl, h[:10])


def test_integrability_of_a_flat_map_is_undecided():
    flat = np.zeros((16, 16, 3))
    flat[..., 2] = 1.0
    assert pool.integrability_ratio(flat) == 1.0
    with pytest.raises(ValueError):
        pool.integrability_ratio(np.zeros((4, 4)))


def test_normal_statistics():
    _, dx, drow = _height()
    n = _opengl_normals(dx, drow)
    stats = pool.normal_statistics(n)
    assert stats["mean_z"] == pytest.approx(float(n[..., 2].mean()))
    assert 0 < stats["p05_z"] < stats["mean_z"] < 1
    assert abs(stats["mean_x"]) < 0.05 and abs(stats["mean_y"]) < 0.05  # a tiling surface


# ------------------------------------------------------------------------------- duplicates


def _picture(seed: int, size: int = 128) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.random((8, 8))
    return np.kron(small, np.ones((size // 8, size // 8))) + 0.05 * rng.random((size, size))


def test_hamming():
    assert pool.hamming(0b1011, 0b0001) == 2
    assert pool.hamming(5, 5) == 0


def test_perceptual_hash_keeps_near_duplicates_close_and_others_apart():
    a = _picture(1)
    rng = np.random.default_rng(7)
    variants = {
        "noise": np.clip(a + 0.03 * rng.standard_normal(a.shape), 0, None),
        "half size": a.reshape(64, 2, 64, 2).mean(axis=(1, 3)),
        "darker": 0.7 * a,
        "crop of 4 px": a[2:-2, 2:-2],
    }
    ha = pool.perceptual_hash(a)
    for name, v in variants.items():
        assert pool.hamming(ha, pool.perceptual_hash(v)) <= pool.DUPLICATE_DISTANCE, name
    others = [pool.hamming(ha, pool.perceptual_hash(_picture(s))) for s in range(2, 12)]
    assert min(others) > 2 * pool.DUPLICATE_DISTANCE
    with pytest.raises(ValueError, match="32x32"):
        pool.perceptual_hash(np.zeros((16, 64)))


def _material(seed: int) -> tuple[np.ndarray, np.ndarray]:
    colour = np.repeat(_picture(seed)[..., None], 3, axis=-1) * 0.5
    _, dx, drow = _height(128, seed)
    return colour, _opengl_normals(dx, drow)


def test_find_duplicates_on_synthetic_near_duplicates():
    a_colour, a_normal = _material(1)
    b_colour, b_normal = _material(2)
    recoloured = a_colour * np.array([1.0, 0.8, 0.6])          # same luminance pattern, new hue
    renoised = a_normal + 0.01 * np.random.default_rng(3).standard_normal(a_normal.shape)
    same_colour_new_relief = (a_colour, b_normal)               # a distinct material
    hashes = [pool.material_hashes(a_colour, a_normal), pool.material_hashes(b_colour, b_normal),
              pool.material_hashes(recoloured, renoised), pool.material_hashes(*same_colour_new_relief)]
    dropped = pool.find_duplicates(hashes)
    assert dropped == {2: "entry 0"}
    # Against a reference set: the first material is already there.
    assert pool.find_duplicates(hashes[:2], reference=[hashes[0]]) == {0: "reference 0"}


# ---------------------------------------------------------------------------------- licences


@pytest.mark.parametrize(("licence", "allowed"), [
    ("CC0-1.0", True), ("CC0", True), ("public-domain", True), ("FischKopF-public-domain", True),
    ("CC-BY-3.0", True), ("CC-BY-4.0", True), ("CC-BY-SA-3.0", True), ("CC-BY-SA-3.0+", True),
    ("CC-BY-SA-3.0-AU", True), ("FAL-1.3", True),
    ("GPL-3+", False), ("GPL-2", False), ("CC-BY-NC-SA-3.0", False), ("CC-BY-ND-4.0", False),
    ("Expat", False), ("Zlib", False), ("", False), ("CC-BY-SA-3.0 and GPL-3+", False),
    ("CC-BY-SA-3.0+ and Mark-Policy", False), ("GPL-2+ or CC-BY-SA-3.0", True),
])
def test_licence_allowed(licence, allowed):
    assert pool.licence_allowed(licence) is allowed


def test_debian_copyright_last_matching_paragraph_wins():
    text = """Format: https://www.debian.org/doc/packaging-manuals/copyright-format/1.0/
Upstream-Name: game

Files: *
Copyright: the team
License: GPL-3+

Files: data/textures/a_Normal.png
       data/textures/b_*.png
Copyright: an artist
License: CC-BY-SA-3.0

Files: data/textures/b_gloss.png
License: CC0

License: GPL-3+
 The licence text.
"""
    paragraphs = pool.copyright_licences(text)
    assert [lic for _, lic in paragraphs] == ["GPL-3+", "CC-BY-SA-3.0", "CC0"]
    assert pool.licence_of(paragraphs, "data/textures/a_Normal.png") == "CC-BY-SA-3.0"
    assert pool.licence_of(paragraphs, "data/textures/b_x.png") == "CC-BY-SA-3.0"
    assert pool.licence_of(paragraphs, "data/textures/b_gloss.png") == "CC0"
    assert pool.licence_of(paragraphs, "data/other/c.png") == "GPL-3+"
    assert pool.licence_of([], "x") == ""


# ----------------------------------------------------------------------------------- writing


def test_downscale_box_filters_by_powers_of_two():
    values = np.arange(16, dtype=np.float32).reshape(4, 4, 1)
    out = pool.downscale(values, max_side=2)
    np.testing.assert_allclose(out[..., 0], [[2.5, 4.5], [10.5, 12.5]])
    assert pool.downscale(values, max_side=4) is not None and pool.downscale(values, max_side=4).shape == (4, 4, 1)
    assert pool.downscale(np.zeros((1100, 700, 3)), 512).shape == (275, 175, 3)


def test_written_folder_loads_as_the_pbr_layout(tmp_path):
    colour, normal = _material(4)
    roughness = np.full(colour.shape[:2] + (1,), 0.49, dtype=np.float32)
    metallic = np.zeros_like(roughness)
    metallic[:32] = 1.0
    m = pool.PoolMaterial("family__thing", colour, normal.astype(np.float32), roughness, metallic,
                          record={"id": "family__thing", "licence": "CC0-1.0"})
    folder = pool.write_pbr_folder(m, tmp_path)
    assert sorted(p.name for p in folder.iterdir()) == ["basecolor.png", "material.json", "metallic.png",
                                                       "normal.png", "roughness.png"]
    assert find_materials(tmp_path) == [folder]
    loaded = load_material(folder)
    assert loaded.layout == "pbr"
    np.testing.assert_allclose(loaded.maps["roughness"], roughness, atol=1 / 255)
    # Normals survive 8-bit storage (OpenGL, no flip on the way).
    cos = (loaded.maps["normal"] * normal).sum(axis=-1)
    assert cos.min() > 0.995
    # Dielectric rows: diffuse = base colour, F0 = 0.04; metal rows: diffuse 0, F0 = base colour.
    np.testing.assert_allclose(loaded.maps["diffuse"][40:], colour[40:], atol=0.01)
    np.testing.assert_allclose(loaded.maps["specular"][40:], 0.04, atol=1e-3)
    np.testing.assert_allclose(loaded.maps["diffuse"][:32], 0.0, atol=1e-6)
    record = json.loads((folder / "material.json").read_text())
    assert record["normal_convention"] == "OpenGL (+Y)" and record["licence"] == "CC0-1.0"


def test_a_family_folder_is_a_material_folder_source(tmp_path):
    # What a ``material_folder`` training source does with data/pool/<family>: load_materials
    # finds every folder and downscales to the source's max_size.
    from surfacenet_cli.training.materials import load_materials

    for seed in (5, 6):
        colour, normal = _material(seed)
        rough = np.full(colour.shape[:2] + (1,), 0.4, dtype=np.float32)
        pool.write_pbr_folder(pool.PoolMaterial(f"fam__m{seed}", colour, normal.astype(np.float32), rough),
                              tmp_path / "fam")
    materials, skipped = load_materials(tmp_path / "fam", max_size=64)
    assert skipped == [] and [m.name for m in materials] == ["fam__m5", "fam__m6"]
    assert all(m.size == (64, 64) and m.layout == "pbr" for m in materials)
