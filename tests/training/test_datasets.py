"""Material loaders (every layout), metal/rough conversion, augmentation geometry, datasets.

Every test writes its own tiny images; nothing here reads ../shared.
"""

from __future__ import annotations

import json
import warnings
from itertools import islice
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from surfacenet_cli.conventions import CHANNEL_SLICES, MAP_NAMES
from surfacenet_cli.errors import DatasetError
from surfacenet_cli.training import materials as mat

# ------------------------------------------------------------------------------ helpers


def write_image(path: Path, values: np.ndarray, bits: int = 8) -> np.ndarray:
    """Write [0, 1] values as an 8/16-bit image; returns the values as stored (quantised)."""
    values = np.atleast_3d(np.asarray(values, dtype=np.float64))
    top = 2**bits - 1
    codes = np.round(np.clip(values, 0, 1) * top).astype(np.uint8 if bits == 8 else np.uint16)
    spec = oiio.ImageSpec(codes.shape[1], codes.shape[0], codes.shape[2], "uint8" if bits == 8 else "uint16")
    out = oiio.ImageOutput.create(str(path))
    assert out is not None, oiio.geterror()
    assert out.open(str(path), spec)
    assert out.write_image(codes)
    out.close()
    return codes.astype(np.float64) / top


def srgb_decode(x):
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def srgb_encode(x):
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0), 1 / 2.4) - 0.055)


def random_normals(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    n = np.concatenate([rng.uniform(-0.6, 0.6, (h, w, 2)), np.ones((h, w, 1))], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def decode_normal_codes(stored: np.ndarray) -> np.ndarray:
    n = stored * 2 - 1
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def make_strip(path: Path, size: int, *, render: bool, seed: int = 0) -> dict[str, np.ndarray]:
    """Write a strip [render?] normal diffuse roughness specular; return the stored tiles."""
    rng = np.random.default_rng(seed)
    tiles = {
        "render": rng.uniform(0, 1, (size, size, 3)),
        "normal": (random_normals(rng, size, size) + 1) / 2,
        "diffuse": rng.uniform(0, 1, (size, size, 3)),
        "roughness": np.repeat(rng.uniform(0, 1, (size, size, 1)), 3, axis=-1),
        "specular": rng.uniform(0, 0.2, (size, size, 3)),
    }
    order = (["render"] if render else []) + ["normal", "diffuse", "roughness", "specular"]
    stored = write_image(path, np.concatenate([tiles[k] for k in order], axis=1))
    return {k: stored[:, i * size : (i + 1) * size] for i, k in enumerate(order)}


# ------------------------------------------------------------------------------ strips


@pytest.mark.parametrize("render", [False, True])
def test_strip_loads_with_the_stated_encoding(tmp_path, render):
    stored = make_strip(tmp_path / "mat_a.png", 16, render=render)
    sample = mat.load_strip(tmp_path / "mat_a.png")
    assert sample.name == "mat_a" and sample.layout == "strip"
    assert sample.size == (16, 16)
    # README convention: maps stored linear, normal (n + 1) / 2.
    np.testing.assert_allclose(sample.maps["diffuse"], stored["diffuse"], atol=1e-6)
    np.testing.assert_allclose(sample.maps["specular"], stored["specular"], atol=1e-6)
    np.testing.assert_allclose(sample.maps["roughness"][..., 0], stored["roughness"][..., 0], atol=1e-6)
    np.testing.assert_allclose(sample.maps["normal"], decode_normal_codes(stored["normal"]), atol=1e-5)
    assert sample.maps["roughness"].shape == (16, 16, 1)
    if render:
        np.testing.assert_allclose(sample.image, stored["render"], atol=1e-6)
    else:
        assert sample.image is None
    stacked = sample.stacked()
    assert stacked.shape == (16, 16, 10) and stacked.dtype == np.float32
    np.testing.assert_array_equal(stacked[..., CHANNEL_SLICES["normal"]], sample.maps["normal"])


def test_strip_encoding_is_read_from_one_table(tmp_path):
    stored = make_strip(tmp_path / "m.png", 8, render=False)
    encoding = dict(mat.STRIP_ENCODING, diffuse="srgb")
    sample = mat.load_strip(tmp_path / "m.png", encoding=encoding)
    np.testing.assert_allclose(sample.maps["diffuse"], srgb_decode(stored["diffuse"]), atol=1e-6)


def test_strip_of_wrong_shape_is_an_error_naming_it(tmp_path):
    write_image(tmp_path / "odd.png", np.zeros((16, 48, 3)))
    with pytest.raises(DatasetError, match=r"odd\.png.*48x16"):
        mat.load_strip(tmp_path / "odd.png")


def test_bad_files_are_skipped_by_name_and_the_rest_loads(tmp_path):
    make_strip(tmp_path / "good.png", 8, render=False)
    write_image(tmp_path / "wrong_shape.png", np.zeros((8, 24, 3)))
    (tmp_path / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    messages: list[str] = []
    materials, skipped = mat.load_materials(tmp_path, on_skip=messages.append)
    assert [m.name for m in materials] == ["good"]
    assert len(skipped) == 2 and len(messages) == 2
    assert any("wrong_shape.png" in s for s in skipped)
    assert any("corrupt.png" in s for s in skipped)
    assert all(m.startswith("skipped ") for m in messages)


def test_skips_warn_by_default(tmp_path):
    make_strip(tmp_path / "good.png", 8, render=False)
    write_image(tmp_path / "bad.png", np.zeros((8, 8, 3)))
    with pytest.warns(UserWarning, match=r"bad\.png"):
        mat.load_materials(tmp_path)


def test_nothing_usable_is_a_dataset_error(tmp_path):
    write_image(tmp_path / "bad.png", np.zeros((8, 8, 3)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(DatasetError, match="no usable material"):
            mat.load_materials(tmp_path)
    with pytest.raises(DatasetError, match="no usable material"):
        mat.load_materials(tmp_path / "missing", on_skip=lambda m: None)


def test_names_select_materials_and_missing_names_are_reported(tmp_path):
    for name in ("a", "b", "c"):
        make_strip(tmp_path / f"{name}.png", 8, render=False)
    materials, skipped = mat.load_materials(tmp_path, names=["c", "a", "zz"], on_skip=lambda m: None)
    assert [m.name for m in materials] == ["c", "a"]
    assert len(skipped) == 1 and "zz" in skipped[0]


def test_max_size_downscales_by_box_filter(tmp_path):
    stored = make_strip(tmp_path / "m.png", 16, render=False)
    materials, _ = mat.load_materials(tmp_path, max_size=8)
    diffuse = materials[0].maps["diffuse"]
    assert diffuse.shape == (8, 8, 3)
    np.testing.assert_allclose(diffuse, stored["diffuse"].reshape(8, 2, 8, 2, 3).mean(axis=(1, 3)), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(materials[0].maps["normal"], axis=-1), 1, atol=1e-5)


# ------------------------------------------------------------------------------ folders


def test_authors_folder_layout(tmp_path):
    rng = np.random.default_rng(1)
    folder = tmp_path / "mat"
    (folder / "render").mkdir(parents=True)
    d = write_image(folder / "diffuse.png", rng.uniform(0, 1, (8, 8, 3)))
    n = write_image(folder / "normal.png", (random_normals(rng, 8, 8) + 1) / 2)
    r = write_image(folder / "roughness.png", rng.uniform(0, 1, (8, 8)))
    s = write_image(folder / "specular.png", rng.uniform(0, 1, (8, 8, 3)))
    photo = write_image(folder / "render" / "0.png", rng.uniform(0, 1, (8, 8, 3)))
    assert mat.detect_layout(folder) == "authors"
    sample = mat.load_material(folder)
    np.testing.assert_allclose(sample.maps["diffuse"], d, atol=1e-6)
    np.testing.assert_allclose(sample.maps["specular"], s, atol=1e-6)
    np.testing.assert_allclose(sample.maps["roughness"], r, atol=1e-6)
    np.testing.assert_allclose(sample.maps["normal"], decode_normal_codes(n), atol=1e-5)
    np.testing.assert_allclose(sample.image, photo, atol=1e-6)


def test_metal_rough_conversion_hand_computed():
    base = np.array([[[0.8, 0.4, 0.2], [0.5, 0.5, 0.5]]])
    metal = np.array([[[1.0], [0.25]]])
    diffuse, specular = mat.metal_rough_to_diffuse_specular(base, metal)
    # Pixel 0: full metal -> black diffuse, specular = basecolor.
    np.testing.assert_allclose(diffuse[0, 0], [0, 0, 0], atol=1e-7)
    np.testing.assert_allclose(specular[0, 0], [0.8, 0.4, 0.2], atol=1e-7)
    # Pixel 1: 0.5 * 0.75 = 0.375; 0.04 * 0.75 + 0.5 * 0.25 = 0.155.
    np.testing.assert_allclose(diffuse[0, 1], [0.375] * 3, atol=1e-7)
    np.testing.assert_allclose(specular[0, 1], [0.155] * 3, atol=1e-7)


def test_pbr_folder_decodes_srgb_basecolor_before_converting(tmp_path):
    rng = np.random.default_rng(2)
    folder = tmp_path / "src__Thing"
    folder.mkdir()
    base = write_image(folder / "basecolor.png", rng.uniform(0, 1, (8, 8, 3)))
    normal = write_image(folder / "normal.png", (random_normals(rng, 8, 8) + 1) / 2)
    rough = write_image(folder / "roughness.png", rng.uniform(0, 1, (8, 8)))
    metal = write_image(folder / "metallic.png", (rng.uniform(0, 1, (8, 8)) > 0.5).astype(float))
    (folder / "material.json").write_text(json.dumps({"normal_convention": "OpenGL (+Y)", "notes": ""}))
    assert mat.detect_layout(folder) == "pbr"
    sample = mat.load_material(folder)
    lin = srgb_decode(base)
    m = metal[..., :1]
    np.testing.assert_allclose(sample.maps["diffuse"], lin * (1 - m), atol=1e-5)
    np.testing.assert_allclose(sample.maps["specular"], 0.04 * (1 - m) + lin * m, atol=1e-5)
    np.testing.assert_allclose(sample.maps["roughness"], rough, atol=1e-6)
    np.testing.assert_allclose(sample.maps["normal"], decode_normal_codes(normal), atol=1e-5)


def test_pbr_folder_follows_material_json(tmp_path):
    rng = np.random.default_rng(3)
    folder = tmp_path / "dx"
    folder.mkdir()
    write_image(folder / "basecolor.png", rng.uniform(0, 1, (4, 4, 3)))
    normal = write_image(folder / "normal.png", (random_normals(rng, 4, 4) + 1) / 2)
    write_image(folder / "roughness.png", rng.uniform(0, 1, (4, 4)))
    write_image(folder / "metallic.png", np.ones((4, 4)))
    (folder / "material.json").write_text(json.dumps(
        {"normal_convention": "DirectX (-Y)", "notes": "metallic dropped: treat as dielectric."}))
    sample = mat.load_material(folder)
    expected = decode_normal_codes(normal) * np.array([1, -1, 1])
    np.testing.assert_allclose(sample.maps["normal"], expected, atol=1e-5)
    np.testing.assert_allclose(sample.maps["specular"], 0.04, atol=1e-6)  # metallic ignored


def _bumpy_height(size: int) -> tuple[np.ndarray, np.ndarray]:
    """A smooth periodic height field (in [0, 1]) and its +Y-up unit normals, derived analytically
    in float64: n ~ (-dh/dx, +dh/drow, 1) with x and rows in texture widths."""
    u = (np.arange(size) + 0.5) / size
    x, row = np.meshgrid(u, u)
    a = 0.02
    h = a * (np.sin(2 * np.pi * x) * np.cos(4 * np.pi * row) + 0.5 * np.sin(6 * np.pi * (x + row)))
    dhdx = a * (2 * np.pi * np.cos(2 * np.pi * x) * np.cos(4 * np.pi * row) + 3 * np.pi * np.cos(6 * np.pi * (x + row)))
    dhdr = a * (-4 * np.pi * np.sin(2 * np.pi * x) * np.sin(4 * np.pi * row) + 3 * np.pi * np.cos(6 * np.pi * (x + row)))
    n = np.stack([-dhdx, dhdr, np.ones_like(h)], axis=-1)
    return (h - h.min()) / (h.max() - h.min()), n / np.linalg.norm(n, axis=-1, keepdims=True)


def _pbr_with_height(folder: Path, stored_normal: np.ndarray, height: np.ndarray, convention: str) -> np.ndarray:
    rng = np.random.default_rng(9)
    folder.mkdir()
    size = height.shape[0]
    write_image(folder / "basecolor.png", rng.uniform(0, 1, (size, size, 3)))
    write_image(folder / "roughness.png", rng.uniform(0, 1, (size, size)))
    write_image(folder / "height.png", height, bits=16)
    (folder / "material.json").write_text(json.dumps({"normal_convention": convention, "notes": ""}))
    return write_image(folder / "normal.png", (stored_normal + 1) / 2, bits=16)


@pytest.mark.parametrize("label", ["OpenGL (+Y)", "DirectX (-Y)"])
def test_pbr_green_channel_mislabelled_is_corrected_by_the_height_map(tmp_path, label):
    height, true_normal = _bumpy_height(64)
    # Stored in the other convention than the label says: the green channel is flipped.
    stored = true_normal * np.array([1, -1, 1]) if label.startswith("OpenGL") else true_normal
    _pbr_with_height(tmp_path / "m", stored, height, label)
    assert mat.green_contradicts_height(true_normal * np.array([1, -1, 1]), height)
    sample = mat.load_material(tmp_path / "m")
    np.testing.assert_allclose(sample.maps["normal"], true_normal, atol=2e-4)


@pytest.mark.parametrize("flip_height", [False, True])
def test_pbr_correctly_labelled_normals_stand_whatever_the_height_sign(tmp_path, flip_height):
    height, true_normal = _bumpy_height(64)
    # An inverted height map (white = low) says nothing about the green channel alone.
    stored = _pbr_with_height(tmp_path / "m", true_normal, 1 - height if flip_height else height, "OpenGL (+Y)")
    sample = mat.load_material(tmp_path / "m")
    np.testing.assert_allclose(sample.maps["normal"], decode_normal_codes(stored), atol=1e-5)


def test_pbr_unrelated_height_map_leaves_the_label_alone(tmp_path):
    rng = np.random.default_rng(5)
    _, true_normal = _bumpy_height(64)
    stored = _pbr_with_height(tmp_path / "m", true_normal * np.array([1, -1, 1]), rng.uniform(0, 1, (64, 64)),
                              "OpenGL (+Y)")
    sample = mat.load_material(tmp_path / "m")
    np.testing.assert_allclose(sample.maps["normal"], decode_normal_codes(stored), atol=1e-5)


def test_named_layout_ambientcg_dx_gloss(tmp_path):
    rng = np.random.default_rng(4)
    folder = tmp_path / "Metal_09"
    folder.mkdir()
    base = write_image(folder / "Metal_09_1K-PNG_Color.png", rng.uniform(0, 1, (4, 4, 3)))
    normal = write_image(folder / "Metal_09_1K-PNG_NormalDX.png", (random_normals(rng, 4, 4) + 1) / 2)
    gloss = write_image(folder / "Metal_09_1K-PNG_Gloss.png", rng.uniform(0, 1, (4, 4)))
    metal = write_image(folder / "Metal_09_1K-PNG_Metalness.png", np.full((4, 4), 0.6))
    # Distractors: a displacement map whose name contains "metal", an AO map and a preview.
    write_image(folder / "Metal_09_1K-PNG_Displacement.png", np.zeros((4, 4)))
    write_image(folder / "Metal_09_1K-PNG_AmbientOcclusion.png", np.zeros((4, 4)))
    write_image(folder / "Metal_09.png", np.zeros((4, 4, 3)))
    assert mat.detect_layout(folder) == "named"
    sample = mat.load_material(folder)
    lin, m = srgb_decode(base), metal[..., :1]
    np.testing.assert_allclose(sample.maps["diffuse"], lin * (1 - m), atol=1e-5)
    np.testing.assert_allclose(sample.maps["specular"], 0.04 * (1 - m) + lin * m, atol=1e-5)
    np.testing.assert_allclose(sample.maps["roughness"], 1 - gloss, atol=1e-6)
    np.testing.assert_allclose(sample.maps["normal"], decode_normal_codes(normal) * np.array([1, -1, 1]), atol=1e-5)


def test_named_layout_packed_arm(tmp_path):
    rng = np.random.default_rng(5)
    folder = tmp_path / "rusty_metal_04"
    folder.mkdir()
    base = write_image(folder / "rusty_metal_04_diff_1k.png", rng.uniform(0, 1, (4, 4, 3)))
    normal = write_image(folder / "rusty_metal_04_nor_gl_1k.png", (random_normals(rng, 4, 4) + 1) / 2)
    arm = write_image(folder / "rusty_metal_04_arm_1k.png", rng.uniform(0, 1, (4, 4, 3)))
    write_image(folder / "rusty_metal_04_disp_1k.png", np.zeros((4, 4)))
    sample = mat.load_material(folder)
    lin, rough, m = srgb_decode(base), arm[..., 1:2], arm[..., 2:3]
    np.testing.assert_allclose(sample.maps["roughness"], rough, atol=1e-6)
    np.testing.assert_allclose(sample.maps["diffuse"], lin * (1 - m), atol=1e-5)
    np.testing.assert_allclose(sample.maps["specular"], 0.04 * (1 - m) + lin * m, atol=1e-5)
    np.testing.assert_allclose(sample.maps["normal"], decode_normal_codes(normal), atol=1e-5)


def test_named_layout_capture_output(tmp_path):
    """capture writes {stem}_{map}.png with the conventions' encodings (sRGB diffuse/specular)."""
    rng = np.random.default_rng(6)
    folder = tmp_path / "out"
    folder.mkdir()
    d = write_image(folder / "photo_diffuse.png", rng.uniform(0, 1, (4, 4, 3)), bits=16)
    n = write_image(folder / "photo_normal.png", (random_normals(rng, 4, 4) + 1) / 2, bits=16)
    r = write_image(folder / "photo_roughness.png", rng.uniform(0, 1, (4, 4)), bits=16)
    s = write_image(folder / "photo_specular.png", rng.uniform(0, 1, (4, 4, 3)), bits=16)
    sample = mat.load_material(folder)
    np.testing.assert_allclose(sample.maps["diffuse"], srgb_decode(d), atol=1e-5)
    np.testing.assert_allclose(sample.maps["specular"], srgb_decode(s), atol=1e-5)
    np.testing.assert_allclose(sample.maps["roughness"], r, atol=1e-6)
    np.testing.assert_allclose(sample.maps["normal"], decode_normal_codes(n), atol=1e-5)


def test_folder_with_mismatched_map_sizes_is_skipped(tmp_path):
    folder = tmp_path / "m"
    folder.mkdir()
    for name in MAP_NAMES:
        write_image(folder / f"{name}.png", np.full((8 if name != "specular" else 4, 8, 3), 0.5))
    with pytest.raises(DatasetError, match="differ in size"):
        mat.load_material(folder)


def test_find_materials_mixes_strips_and_folders(tmp_path):
    make_strip(tmp_path / "s.png", 4, render=False)
    folder = tmp_path / "f"
    folder.mkdir()
    for name in MAP_NAMES:
        write_image(folder / f"{name}.png", np.full((4, 4, 3), 0.5))
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / "empty_dir").mkdir()
    write_image(tmp_path / "contact_sheet.png", np.zeros((8, 12, 3)))  # not strip-shaped: ignored here
    found = mat.find_materials(tmp_path)
    assert [p.name for p in found] == ["f", "s.png"]
    assert mat.find_materials(folder) == [folder]


def test_folder_written_by_surfacenet_uses_its_declared_encoding(tmp_path):
    """``surfacenet synth`` writes diffuse.png etc. through io.write_map (sRGB diffuse): the file
    metadata wins over the dataset encoding of the authors' layout."""
    from surfacenet_cli import io as sio

    rng = np.random.default_rng(7)
    folder = tmp_path / "synth_0"
    folder.mkdir()
    maps = {
        "diffuse": rng.uniform(0.1, 0.9, (8, 8, 3)).astype(np.float32),
        "normal": random_normals(rng, 8, 8).astype(np.float32),
        "roughness": rng.uniform(0, 1, (8, 8, 1)).astype(np.float32),
        "specular": rng.uniform(0.02, 0.08, (8, 8, 3)).astype(np.float32),
    }
    for name, values in maps.items():
        sio.write_map(folder / f"{name}.png", name, values, fmt="png16")
    sample = mat.load_material(folder)
    for name in MAP_NAMES:
        np.testing.assert_allclose(sample.maps[name], maps[name], atol=2e-4, err_msg=name)


# ------------------------------------------------------------------ geometry (torch)

torch = pytest.importorskip("torch")
datasets = pytest.importorskip("surfacenet_cli.training.datasets")
render_mod = pytest.importorskip("surfacenet_cli.rendering.render")

GEOMETRIES = [
    datasets.Geometry(hflip=h, vflip=v, quarter_turns=k) for h in (False, True) for v in (False, True) for k in range(4)
]


def random_svbrdf(seed: int, size: int, batch: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    n = torch.cat([torch.rand(batch, 2, size, size, generator=g) * 1.2 - 0.6, torch.ones(batch, 1, size, size)], 1)
    n = n / n.norm(dim=1, keepdim=True)
    return torch.cat([
        torch.rand(batch, 3, size, size, generator=g),
        n,
        torch.rand(batch, 1, size, size, generator=g) * 0.8 + 0.1,
        torch.rand(batch, 3, size, size, generator=g) * 0.3,
    ], 1)


def normals_from_height(h: np.ndarray) -> np.ndarray:
    """float64 normals of a height field; x = columns (right), y = up = minus rows."""
    dh_drow, dh_dcol = np.gradient(h)
    n = np.stack([-dh_dcol, dh_drow, np.ones_like(h)], axis=-1)  # dh/dy = -dh/drow
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def numpy_geometry(a: np.ndarray, g) -> np.ndarray:
    """The same geometry on a scalar (H, W) field, with numpy (independent of apply_geometry)."""
    if g.hflip:
        a = a[:, ::-1]
    if g.vflip:
        a = a[::-1, :]
    return np.rot90(a, g.quarter_turns)


@pytest.mark.parametrize("geometry", GEOMETRIES, ids=str)
def test_normals_turn_like_the_normals_of_a_turned_height_field(geometry):
    yy, xx = np.mgrid[0:12, 0:12] / 12.0
    height = np.sin(3 * xx + 1) * np.cos(2 * yy) + 0.5 * xx * yy**2
    svbrdf = torch.zeros(1, 10, 12, 12, dtype=torch.float64)
    svbrdf[0, CHANNEL_SLICES["normal"]] = torch.from_numpy(np.moveaxis(normals_from_height(height), -1, 0).copy())
    turned = datasets.apply_geometry(svbrdf, geometry, svbrdf=True)[0, CHANNEL_SLICES["normal"]].numpy()
    expected = normals_from_height(np.ascontiguousarray(numpy_geometry(height, geometry)))
    np.testing.assert_allclose(np.moveaxis(turned, 0, -1), expected, atol=1e-12)


@pytest.mark.parametrize("geometry", GEOMETRIES, ids=str)
def test_rendering_commutes_with_flips_and_turns_under_a_centred_flash(geometry):
    svbrdf = random_svbrdf(0, 16).double()
    scene = render_mod.flash_scene(1)
    rendered_then_turned = datasets.apply_geometry(render_mod.render(svbrdf, scene), geometry, svbrdf=False)
    turned_then_rendered = render_mod.render(datasets.apply_geometry(svbrdf, geometry, svbrdf=True), scene)
    np.testing.assert_allclose(turned_then_rendered.numpy(), rendered_then_turned.numpy(), rtol=1e-5, atol=1e-7)


def test_turning_normals_without_the_normal_fix_would_break_the_shading():
    """The commutation test can fail: rotating the grid alone changes the shading."""
    svbrdf = random_svbrdf(1, 16)
    scene = render_mod.flash_scene(1)
    g = datasets.Geometry(quarter_turns=1)
    grid_only = torch.rot90(svbrdf, 1, dims=(-2, -1))
    expected = datasets.apply_geometry(render_mod.render(svbrdf, scene), g, svbrdf=False)
    assert (render_mod.render(grid_only, scene) - expected).abs().max() > 1e-2


def test_augment_keeps_photo_and_maps_aligned_and_normals_unit():
    svbrdf = random_svbrdf(2, 40)[0]
    # A stored "photo" equal to the diffuse map: after augmentation it must still equal the
    # augmented diffuse map (same window, same geometry).
    photo = svbrdf[:3].clone()
    for seed in range(6):
        g = torch.Generator().manual_seed(seed)
        maps, image = datasets.augment(svbrdf, photo, crop_size=16, generator=g, scale_range=(0.7, 1.8))
        assert maps.shape == (10, 16, 16) and image.shape == (3, 16, 16)
        torch.testing.assert_close(image, maps[:3], atol=1e-6, rtol=0)
        torch.testing.assert_close(maps[CHANNEL_SLICES["normal"]].norm(dim=0), torch.ones(16, 16))
    # A photo at twice the maps' resolution is cut at the same relative window.
    smooth = torch.nn.functional.interpolate(random_svbrdf(3, 5)[:, :3], size=(40, 40), mode="bilinear")[0]
    svbrdf[:3] = smooth
    photo = torch.nn.functional.interpolate(smooth[None], size=(80, 80), mode="bilinear")[0]
    for seed in range(6):
        g = torch.Generator().manual_seed(seed)
        maps, image = datasets.augment(svbrdf, photo, crop_size=16, generator=g)
        assert float((image - maps[:3]).abs().mean()) < 0.008  # one map pixel off gives > 0.02
    g = torch.Generator().manual_seed(0)
    maps, _ = datasets.augment(svbrdf, crop_size=16, generator=g, scale_range=(1.5, 2.5))
    assert maps.shape == (10, 16, 16)
    torch.testing.assert_close(maps[CHANNEL_SLICES["normal"]].norm(dim=0), torch.ones(16, 16))


def test_random_window_scale_and_bounds():
    g = torch.Generator().manual_seed(0)
    for _ in range(50):
        top, left, side = datasets.random_window(30, 50, 10, (0.5, 2.0), g)
        assert 5 <= side <= 20 and 0 <= top <= 30 - side and 0 <= left <= 50 - side
    assert datasets.random_window(8, 8, 16, (1.0, 1.0), g) == (0, 0, 8)  # small images are upsampled


# ------------------------------------------------------------------ datasets (torch)


def test_render_inputs_is_a_seeded_photo_batch():
    svbrdf = random_svbrdf(3, 16, batch=3)
    a = datasets.render_inputs(svbrdf, generator=torch.Generator().manual_seed(5), natural_fraction=0.5)
    b = datasets.render_inputs(svbrdf, generator=torch.Generator().manual_seed(5), natural_fraction=0.5)
    c = datasets.render_inputs(svbrdf, generator=torch.Generator().manual_seed(6), natural_fraction=0.5)
    assert a.shape == (3, 3, 16, 16) and a.dtype == torch.float32
    assert 0 <= float(a.min()) and float(a.max()) <= 1
    torch.testing.assert_close(a, b)
    assert not torch.equal(a, c)
    natural = datasets.render_inputs(svbrdf, generator=torch.Generator().manual_seed(5), natural_fraction=1.0)
    assert natural.shape == a.shape and float(natural.std()) > 0


def test_material_dataset_items(tmp_path):
    make_strip(tmp_path / "a.png", 24, render=True, seed=1)
    make_strip(tmp_path / "b.png", 24, render=False, seed=2)
    ds = datasets.MaterialDataset.from_paths(tmp_path, crop_size=16, image="none", seed=3, samples_per_epoch=5)
    assert len(ds) == 5
    item = ds[0]
    assert set(item) == {"svbrdf", "name"} and item["svbrdf"].shape == (10, 16, 16)
    torch.testing.assert_close(ds[1]["svbrdf"], ds[1]["svbrdf"])  # seeded: item i is fixed
    assert [ds[i]["name"] for i in range(4)] == ["a", "b", "a", "b"]
    rendered = datasets.MaterialDataset.from_paths(tmp_path, crop_size=16, image="render", seed=3)
    item = rendered[1]
    assert item["image"].shape == (3, 16, 16) and 0 <= float(item["image"].min()) <= float(item["image"].max()) <= 1
    batch = torch.utils.data.default_collate([rendered[0], rendered[1]])
    assert batch["svbrdf"].shape == (2, 10, 16, 16) and batch["image"].shape == (2, 3, 16, 16)
    messages = []
    with pytest.warns(UserWarning, match=r"b\.png.*no stored photo"):
        stored = datasets.MaterialDataset.from_paths(tmp_path, crop_size=16, image="stored", on_skip=messages.append)
    assert stored.names == ["a"] and stored[0]["image"].shape == (3, 16, 16)


def test_material_dataset_with_nothing_usable_is_an_error(tmp_path):
    make_strip(tmp_path / "b.png", 8, render=False)
    with pytest.warns(UserWarning), pytest.raises(DatasetError):
        datasets.MaterialDataset.from_paths(tmp_path, crop_size=8, image="stored")


def test_procedural_stream_is_seeded_and_worker_sharded():
    kwargs = dict(size=32, crop_size=24, seed=11, image="none")
    first = [item["name"] for item in islice(datasets.ProceduralDataset(**kwargs), 3)]
    again = [item for item in islice(datasets.ProceduralDataset(**kwargs), 3)]
    assert first == ["procedural_11", "procedural_12", "procedural_13"]
    assert [i["name"] for i in again] == first
    assert again[0]["svbrdf"].shape == (10, 24, 24)
    loader = torch.utils.data.DataLoader(datasets.ProceduralDataset(**kwargs), batch_size=None, num_workers=2)
    names = [item["name"] for item in islice(loader, 6)]
    assert sorted(names) == [f"procedural_{11 + j}" for j in range(6)]  # no duplicates across workers


def test_procedural_pool_and_disk_cache(tmp_path):
    ds = datasets.ProceduralDataset(size=32, crop_size=32, seed=0, pool_size=2, cache_dir=tmp_path, image="render",
                                    flips=False, rotations=False)
    items = [item for item in islice(ds, 4)]
    assert [i["name"] for i in items] == ["procedural_0", "procedural_1", "procedural_0", "procedural_1"]
    torch.testing.assert_close(items[0]["svbrdf"], items[2]["svbrdf"])
    assert items[0]["image"].shape == (3, 32, 32)
    assert len(list(tmp_path.glob("*.npz"))) == 2
    reloaded = datasets.ProceduralDataset(size=32, crop_size=32, seed=0, pool_size=2, cache_dir=tmp_path,
                                          image="none", flips=False, rotations=False)
    torch.testing.assert_close(next(iter(reloaded))["svbrdf"], items[0]["svbrdf"], atol=1e-3, rtol=1e-3)


def test_real_photo_dataset_skips_unreadable_files(tmp_path):
    rng = np.random.default_rng(8)
    (tmp_path / "sub").mkdir()
    stored = write_image(tmp_path / "p1.png", rng.uniform(0, 1, (20, 30, 3)))
    write_image(tmp_path / "sub" / "p2.png", rng.uniform(0, 1, (16, 18, 3)))
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8\xff garbage")
    messages = []
    ds = datasets.RealPhotoDataset(tmp_path, crop_size=16, seed=0, on_skip=messages.append)
    assert ds.names == ["p1", "p2"] and len(messages) == 1 and "broken.jpg" in messages[0]
    for i in range(len(ds)):
        item = ds[i]
        assert set(item) == {"image", "name"} and item["image"].shape == (3, 16, 16)
    # Without resizing, a crop holds the stored sRGB values (the 8-bit PNG round trip).
    ds = datasets.RealPhotoDataset(tmp_path / "p1.png", crop_size=20, resize_to=20, flips=False, rotations=False)
    crop = ds[0]["image"].numpy()
    assert any(np.allclose(np.moveaxis(crop, 0, -1), stored[:, x : x + 20], atol=2e-3) for x in range(11))
    with pytest.raises(DatasetError):
        datasets.RealPhotoDataset(tmp_path / "broken.jpg", crop_size=16, on_skip=lambda m: None)


def test_recolour_albedo_saturation_gain_and_ceiling():
    svbrdf = random_svbrdf(4, 24)[0]
    sl = CHANNEL_SLICES["diffuse"]
    torch.testing.assert_close(datasets.recolour_albedo(svbrdf, 1.0, 1.0), svbrdf, atol=0, rtol=0)
    # Saturation 0: every channel becomes the pixel's Rec. 709 luminance (float64 reference).
    grey = datasets.recolour_albedo(svbrdf, 1.0, 0.0)
    d = svbrdf[sl].double()
    lum = 0.2126 * d[0] + 0.7152 * d[1] + 0.0722 * d[2]
    for c in range(3):
        torch.testing.assert_close(grey[sl][c].double(), lum, atol=1e-6, rtol=0)
    # Other maps are never touched.
    keep = torch.ones(10, dtype=torch.bool)
    keep[sl] = False
    torch.testing.assert_close(datasets.recolour_albedo(svbrdf, 2.0, 1.5)[keep], svbrdf[keep], atol=0, rtol=0)
    # A plain gain scales exactly while the result stays below the ceiling...
    dim = svbrdf.clone()
    dim[sl] = dim[sl] * 0.3
    torch.testing.assert_close(datasets.recolour_albedo(dim, 2.0, 1.0)[sl], dim[sl] * 2.0, atol=1e-6, rtol=0)
    # ... and is lowered so that the brightest pixels reach the ceiling instead of clipping.
    flat = svbrdf.clone()
    flat[sl] = 0.5
    out = datasets.recolour_albedo(flat, 3.0, 1.0)[sl]
    torch.testing.assert_close(out, torch.full_like(out, datasets.ALBEDO_CEILING), atol=1e-6, rtol=0)
    # Never darker than asked for: a gain below 1 is applied as is.
    torch.testing.assert_close(datasets.recolour_albedo(flat, 0.5, 1.0)[sl], torch.full_like(out, 0.25))


def test_augment_recolours_maps_only_and_refuses_a_stored_photo():
    svbrdf = random_svbrdf(5, 32)[0]
    svbrdf[CHANNEL_SLICES["diffuse"]] *= 0.4  # room below the ceiling for the gain
    g = torch.Generator().manual_seed(0)
    plain, _ = datasets.augment(svbrdf, crop_size=16, generator=torch.Generator().manual_seed(0))
    recoloured, _ = datasets.augment(svbrdf, crop_size=16, generator=g, albedo_gain=(2.0, 2.0),
                                     albedo_saturation=(1.0, 1.0))
    sl = CHANNEL_SLICES["diffuse"]
    # Same window and geometry (drawn first), brighter albedo, same everything else.
    torch.testing.assert_close(recoloured[3:], plain[3:], atol=0, rtol=0)
    assert float(recoloured[sl].mean()) > float(plain[sl].mean()) * 1.2
    with pytest.raises(ValueError, match="stored photo"):
        datasets.augment(svbrdf, svbrdf[:3].clone(), crop_size=16, albedo_gain=(0.5, 2.0))


def test_with_normals_replaces_only_the_normal_map():
    svbrdf = random_svbrdf(6, 20)[0]
    donor = random_svbrdf(7, 20)[0]
    sl = CHANNEL_SLICES["normal"]
    keep = torch.ones(10, dtype=torch.bool)
    keep[sl] = False
    swapped = datasets.with_normals(svbrdf, donor[sl])
    torch.testing.assert_close(swapped[sl], donor[sl], atol=0, rtol=0)
    torch.testing.assert_close(swapped[keep], svbrdf[keep], atol=0, rtol=0)
    flat = datasets.with_normals(svbrdf, None)
    expected = torch.zeros(3, 20, 20)
    expected[2] = 1.0
    torch.testing.assert_close(flat[sl], expected, atol=0, rtol=0)
    torch.testing.assert_close(flat[keep], svbrdf[keep], atol=0, rtol=0)
    assert not torch.equal(svbrdf[sl], flat[sl])  # a new tensor: the input is untouched
    with pytest.raises(ValueError, match="normals must be"):
        datasets.with_normals(svbrdf, donor[sl][:, :10])
