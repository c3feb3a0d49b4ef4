"""Procedural SVBRDF generator: determinism, ranges, physics, normals from height, the synth CLI."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from click.testing import CliRunner

from surfacenet_cli.conventions import CHANNEL_SLICES, MAP_NAMES, MAPS
from surfacenet_cli.training.procedural import (
    FAMILIES,
    METALS,
    ROUGHNESS_RANGE,
    Material,
    generate_material,
    get_family,
    height_to_normal,
    to_svbrdf_array,
)
from surfacenet_cli.training.procedural.noise import fbm, value_noise, voronoi

SIZE = 64
METAL_FAMILIES = tuple(f for f, spec in FAMILIES.items() if spec.metal == "always")
DIELECTRIC_FAMILIES = tuple(f for f, spec in FAMILIES.items() if spec.metal == "never")


def test_metal_classification_covers_the_metal_families():
    assert {"brushed_metal", "hammered_metal"} <= set(METAL_FAMILIES)
    assert {"bricks", "planks", "fabric", "plaster"} <= set(DIELECTRIC_FAMILIES)
    assert all(spec.metal in ("never", "always", "sometimes") for spec in FAMILIES.values())


def _all_maps(m: Material) -> dict[str, np.ndarray]:
    return {**m.maps(), "height": m.height}


@pytest.fixture(scope="module")
def one_per_family() -> dict[str, list[Material]]:
    return {f: [generate_material(seed, SIZE, f) for seed in range(3)] for f in FAMILIES}


def test_at_least_ten_families_and_unknown_name_lists_valid_ones():
    assert len(FAMILIES) >= 10
    with pytest.raises(ValueError, match="valid families: .*bricks"):
        generate_material(0, SIZE, "marble-ish")
    with pytest.raises(ValueError, match="valid families"):
        get_family("nope")


def test_same_seed_is_bitwise_identical_and_seeds_differ():
    a, b = generate_material(7, SIZE), generate_material(7, SIZE)
    assert (a.family, a.mixed_with, a.height_scale) == (b.family, b.mixed_with, b.height_scale)
    for name, values in _all_maps(a).items():
        np.testing.assert_array_equal(values, _all_maps(b)[name], err_msg=name)
    c = generate_material(8, SIZE, a.family)
    d = generate_material(7, SIZE, a.family)
    assert not np.array_equal(c.diffuse, d.diffuse)
    assert not np.array_equal(c.height, d.height)


def test_a_seed_draws_the_same_family_and_mix_at_every_size():
    for seed in range(6):
        a, b = generate_material(seed, 32), generate_material(seed, 48)
        assert (a.family, a.mixed_with) == (b.family, b.mixed_with)
        assert b.diffuse.shape == (48, 48, 3)


def test_shapes_dtypes_ranges_and_unit_normals(one_per_family):
    for family, mats in one_per_family.items():
        for m in mats:
            assert m.family == family and m.mixed_with is None
            for name, values in _all_maps(m).items():
                channels = MAPS[name].channels if name in MAPS else 1
                assert values.shape == (SIZE, SIZE, channels), (family, name)
                assert values.dtype == np.float32, (family, name)
                assert np.isfinite(values).all(), (family, name)
            for name in ("diffuse", "specular", "height"):
                v = _all_maps(m)[name]
                assert v.min() >= 0.0 and v.max() <= 1.0, (family, name)
            assert ROUGHNESS_RANGE[0] <= m.roughness.min() and m.roughness.max() <= ROUGHNESS_RANGE[1]
            norm = np.linalg.norm(m.normal.astype(np.float64), axis=-1)
            np.testing.assert_allclose(norm, 1.0, atol=1e-5, err_msg=family)
            assert (m.normal[..., 2] > 0).all(), family
            assert m.height.min() == 0.0 and m.height.max() == 1.0 and m.height_scale > 0, family


def test_every_family_is_reached_by_random_draws():
    seen = {generate_material(seed, 32, mix_probability=0.0).family for seed in range(150)}
    assert seen == set(FAMILIES)


def test_mixing_happens_and_names_a_different_second_family():
    mats = [generate_material(seed, 32, mix_probability=1.0) for seed in range(12)]
    assert all(m.mixed_with is not None and m.mixed_with != m.family for m in mats)
    assert all(generate_material(seed, 32, "bricks").mixed_with is None for seed in range(5))


def test_dielectrics_have_grey_specular_in_plausible_range(one_per_family):
    for family in DIELECTRIC_FAMILIES:
        for m in one_per_family[family]:
            s = m.specular
            assert s.min() >= 0.02 - 1e-6 and s.max() <= 0.08 + 1e-6, family
            np.testing.assert_array_equal(s[..., 0], s[..., 1], err_msg=family)
            np.testing.assert_array_equal(s[..., 1], s[..., 2], err_msg=family)
            # Natural albedo: most pixels within 0.03–0.8 linear, not saturated random RGB.
            d = m.diffuse
            inside = ((d >= 0.005) & (d <= 0.8)).all(axis=-1).mean()
            assert d.max() <= 0.9, family
            assert inside > 0.9, (family, inside)


def test_metals_have_near_black_diffuse_and_metal_specular(one_per_family):
    chroma = []
    for family in METAL_FAMILIES:
        for seed in range(8):
            m = one_per_family[family][seed] if seed < 3 else generate_material(seed, SIZE, family)
            assert m.diffuse.max() < 0.03, family
            assert m.specular.mean() > 0.25, family  # far above any dielectric's 0.02–0.08
            chroma.append(float((m.specular[..., 0] - m.specular[..., 2]).mean()))
    # Some draws are gold/copper/brass: clearly coloured (red above blue), none bluish.
    assert max(chroma) > 0.15
    assert min(chroma) > -0.05
    f0 = np.array(list(METALS.values()))
    assert (f0.max(axis=1) >= 0.5).all() and (f0 <= 1.0).all()


def test_roughness_follows_structure():
    # Mortar (low height) is rougher than the bricks it separates, on every draw of the family
    # (before the finishing pass, whose rare wetness may pool smooth water in the joints).
    for seed in range(4):
        layer = get_family("bricks").fn(np.random.default_rng(seed), 128)
        h, r = layer.height, layer.roughness
        low, high = h < np.quantile(h, 0.05), h > np.quantile(h, 0.5)
        assert r[low].mean() > r[high].mean() + 0.05, seed


def test_height_to_normal_against_float64_finite_differences():
    rng = np.random.default_rng(3)
    h = rng.random((32, 32))
    scale = 0.01
    n = height_to_normal(h.astype(np.float32), scale)
    # Independent reference: periodic central differences in float64, +Y up = -row.
    pad = np.pad(h * scale, 1, mode="wrap")
    dhdx = (pad[1:-1, 2:] - pad[1:-1, :-2]) / (2.0 / 32)
    dhdy_up = -(pad[2:, 1:-1] - pad[:-2, 1:-1]) / (2.0 / 32)
    ref = np.stack([-dhdx, -dhdy_up, np.ones_like(h)], -1)
    ref /= np.linalg.norm(ref, axis=-1, keepdims=True)
    np.testing.assert_allclose(n, ref, atol=1e-5)


def test_bump_normals_lean_outwards_with_plus_y_up():
    size = 65
    r, c = np.mgrid[0:size, 0:size]
    bump = np.exp(-((r - 32) ** 2 + (c - 32) ** 2) / 60.0)
    n = height_to_normal(bump, 0.05)
    assert n[24, 32, 1] > 0.1 and abs(n[24, 32, 0]) < 1e-6  # upper edge (smaller row): +Y
    assert n[40, 32, 1] < -0.1  # lower edge: -Y
    assert n[32, 40, 0] > 0.1 and n[32, 24, 0] < -0.1  # right edge +X, left edge -X
    np.testing.assert_allclose(n[32, 32], [0, 0, 1], atol=1e-6)


def test_material_normals_are_derived_from_its_height(one_per_family):
    for family, mats in one_per_family.items():
        m = mats[0]
        np.testing.assert_allclose(m.normal, height_to_normal(m.height, m.height_scale), atol=1e-6,
                                   err_msg=family)
        assert np.abs(m.normal[..., :2]).max() > 0.003, family  # not flat (polished marble is nearly)


def _seam_ratio(x: np.ndarray, axis: int) -> float:
    """Wrap-around step over the largest step between neighbouring lines inside (joints included:
    a grid may put a joint exactly on the seam, and sub-pixel alignment makes it up to ~2x sharper)."""
    other = tuple(a for a in range(x.ndim) if a != axis)
    inner = np.abs(np.diff(x, axis=axis)).mean(axis=other).max()
    seam = np.abs(np.take(x, 0, axis=axis) - np.take(x, -1, axis=axis)).mean()
    return float(seam / (inner + 1e-9))


def test_seam_ratio_detects_a_non_periodic_map():
    ramp = np.tile(np.linspace(0, 1, SIZE, dtype=np.float32), (SIZE, 1))
    assert _seam_ratio(ramp, 1) > 10
    assert _seam_ratio(np.roll(ramp, SIZE // 2, axis=1), 1) <= 2.0  # jump moved inside: seam smooth


@pytest.mark.parametrize("family", [f for f in FAMILIES if f not in ("brushed_metal", "plastic")])
def test_maps_tile_seamlessly(family):
    # Scratched families use straight lines at arbitrary angles and are the documented exception.
    for seed in range(2):
        m = generate_material(seed, SIZE, family)
        for name, x in (("height", m.height), ("diffuse", m.diffuse), ("roughness", m.roughness)):
            for axis in (0, 1):
                assert _seam_ratio(x, axis) <= 2.0, (family, seed, name, axis)


def test_material_maps_are_read_only():
    m = generate_material(1, 32, "tiles")
    with pytest.raises(ValueError):
        m.diffuse[0, 0, 0] = 1.0


def test_stacked_array_in_conventions_order():
    m = generate_material(1, 32, "tiles")
    a = to_svbrdf_array(m)
    assert a.shape == (10, 32, 32) and a.dtype == np.float32
    for name in MAP_NAMES:
        np.testing.assert_array_equal(np.moveaxis(a[CHANNEL_SLICES[name]], 0, -1), getattr(m, name))


def test_noise_is_periodic_and_standardised():
    rng = np.random.default_rng(0)
    f = fbm(rng, 64, 4, 4)
    assert abs(f.mean()) < 1e-5 and abs(f.std() - 1) < 1e-4
    # Periodic: the jump across the wrap-around seam is like any neighbouring step.
    assert np.abs(f[:, 0] - f[:, -1]).mean() < 2 * np.abs(np.diff(f, axis=1)).mean()
    v = value_noise(rng, 32, 1)
    np.testing.assert_allclose(v, v[0, 0], atol=1e-6)  # one cell = constant
    vor = voronoi(rng, 48, 4, jitter=0.0)  # regular grid: points at cell centres
    assert vor.f1.max() <= np.sqrt(0.5) + 1e-5
    assert len(np.unique(vor.cell)) == 16
    assert (vor.f2 >= vor.f1).all()


def test_cli_synth_writes_material_folders_index_and_sheet(tmp_path):
    pytest.importorskip("torch")
    from surfacenet_cli.cli import main

    out = tmp_path / "synth"
    result = CliRunner().invoke(main, ["synth", "-n", "2", "-o", str(out), "--size", "64", "--seed", "5",
                                       "--family", "bricks", "--family", "brushed_metal"])
    assert result.exit_code == 0, result.output
    folders = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert folders == ["00000_bricks", "00001_brushed_metal"]
    for folder in folders:
        names = sorted(os.listdir(out / folder))
        assert names == sorted(["diffuse.png", "normal.png", "roughness.png", "specular.png", "height.png",
                                "material.json"])
    info = json.loads((out / "00001_brushed_metal" / "material.json").read_text())
    assert info["seed"] == 6 and info["family"] == "brushed_metal"
    index = json.loads((out / "index.json").read_text())
    assert [m["folder"] for m in index["materials"]] == folders

    import OpenImageIO as oiio

    from surfacenet_cli.io import read_map

    spec = oiio.ImageInput.open(str(out / "00000_bricks" / "height.png")).spec()
    assert (spec.nchannels, spec.format) == (1, oiio.TypeDesc("uint16"))
    sheet = oiio.ImageInput.open(str(out / "contact_sheet.png")).spec()
    assert sheet.height > 2 * 64 and sheet.width > 6 * 64
    # The maps read back match the generated material within 8-bit precision.
    m = generate_material(5, 64, "bricks")
    np.testing.assert_allclose(read_map(str(out / "00000_bricks" / "roughness.png"), "roughness"),
                               m.roughness, atol=1 / 255)


def test_cli_synth_rejects_unknown_family(tmp_path):
    from surfacenet_cli.cli import main

    result = CliRunner().invoke(main, ["synth", "-n", "1", "-o", str(tmp_path), "--family", "cheese"])
    assert result.exit_code == 2 and "bricks" in result.output


def test_cli_synth_reports_an_unusable_output_in_one_line(tmp_path):
    from surfacenet_cli.cli import main

    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    result = CliRunner().invoke(main, ["synth", "-n", "1", "-o", str(blocker / "out"), "--size", "16",
                                       "--sheet-rows", "0"])
    assert result.exit_code == 1
    assert str(blocker) in result.output and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1
