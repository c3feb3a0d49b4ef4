"""``surfacenet capture`` derived maps: --workflow, --maps basecolor/metallic/orm/height."""

from __future__ import annotations

import numpy as np
import OpenImageIO as oiio
import pytest
from cli_helpers import random_photo
from test_capture_cli import expected_maps, invoke

from surfacenet_cli.capture import model_maps_for, parse_maps, select_maps
from surfacenet_cli.conventions import HEIGHT_OFFSET_KEY, HEIGHT_SCALE_KEY, OUTPUT_MAP_NAMES
from surfacenet_cli.height import height_from_normals
from surfacenet_cli.io import read_map, read_metadata, read_pixels

METAL_ROUGH = ["basecolor", "metallic", "normal", "orm", "roughness"]


def _metal_rough_reference(diffuse: np.ndarray, specular: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Independent float64 inverse: the luminance quadratic solved with np.roots, pixel by pixel."""
    luma = np.array([0.2126, 0.7152, 0.0722])
    dl, sl = diffuse @ luma, specular @ luma
    metal = np.zeros(dl.shape)
    for index in np.ndindex(dl.shape):
        if sl[index] > 0.04 + 1e-6:
            roots = np.roots([0.04, dl[index] + sl[index] - 0.08, 0.04 - sl[index]]).real
            metal[index] = np.clip(roots.max(), 0, 1)
    m = metal[..., None]
    w = m * m
    base = (1 - w) * diffuse / np.maximum(1 - m, 1e-6) + w * (specular - 0.04 * (1 - m)) / np.maximum(m, 1e-6)
    return np.clip(base, 0, 1), m


def test_select_maps_rule():
    assert select_maps() == ("diffuse", "normal", "roughness", "specular")
    assert select_maps(workflow="metal-rough") == ("normal", "roughness", "basecolor", "metallic", "orm")
    assert select_maps("height") == ("height",)  # --maps alone: exactly those
    assert select_maps("height,diffuse", "metal-rough") == ("diffuse", "normal", "roughness", "basecolor",
                                                             "metallic", "orm", "height")  # both: the union
    assert select_maps(["normal"], "spec-rough") == ("diffuse", "normal", "roughness", "specular")
    with pytest.raises(ValueError, match="valid workflows: spec-rough, metal-rough"):
        select_maps(workflow="pbr")
    with pytest.raises(ValueError, match="valid maps: " + ", ".join(OUTPUT_MAP_NAMES)):
        parse_maps("normal,ao")


def test_model_maps_for_pulls_in_the_sources():
    assert model_maps_for(["height"]) == ("normal",)
    assert model_maps_for(["metallic"]) == ("diffuse", "specular")
    assert model_maps_for(["orm", "normal"]) == ("diffuse", "normal", "roughness", "specular")


def test_metal_rough_workflow_values(tmp_path, model):
    photo = random_photo(tmp_path / "wall.png", 40, 48)
    out = tmp_path / "out"
    result = invoke(str(photo), "--model", str(model), "-o", str(out), "--format", "exr32",
                    "--workflow", "metal-rough", "--tile", "32", "--overlap", "8")
    assert result.exit_code == 0, result.stderr
    assert sorted(p.name for p in out.iterdir()) == sorted(f"wall_{m}.exr" for m in METAL_ROUGH)
    expected = expected_maps(oiio.ImageBuf(str(photo)).get_pixels(oiio.UINT8))
    base, metal = _metal_rough_reference(expected["diffuse"], expected["specular"])
    assert 0.05 < metal.mean() < 0.95  # partly metallic pixels: both base colour formulas count
    np.testing.assert_allclose(read_map(out / "wall_basecolor.exr", "basecolor"), base, atol=2e-3)
    np.testing.assert_allclose(read_map(out / "wall_metallic.exr", "metallic"), metal, atol=2e-3)
    orm = read_pixels(out / "wall_orm.exr")
    assert orm.shape == (40, 48, 3)
    np.testing.assert_array_equal(orm[..., 0], 1.0)
    np.testing.assert_allclose(orm[..., 1:2], expected["roughness"], atol=2e-4)
    np.testing.assert_allclose(orm[..., 2:3], metal, atol=2e-3)
    np.testing.assert_allclose(read_map(out / "wall_normal.exr", "normal"), expected["normal"], atol=2e-4)
    meta = read_metadata(out / "wall_orm.exr")
    assert meta["surfacenet:map"] == "orm" and meta["surfacenet:orm_channels"] == "occlusion,roughness,metallic"


def test_metal_rough_png_encodings(tmp_path, model):
    photo = random_photo(tmp_path / "p.png")
    out = tmp_path / "out"
    result = invoke(str(photo), "--model", str(model), "-o", str(out), "--workflow", "metal-rough")
    assert result.exit_code == 0, result.stderr
    base_exr = tmp_path / "exr"
    assert invoke(str(photo), "--model", str(model), "-o", str(base_exr), "--maps", "basecolor,metallic",
                  "--format", "exr32").exit_code == 0
    linear = read_map(base_exr / "p_basecolor.exr", "basecolor")
    stored = read_pixels(out / "p_basecolor.png")  # sRGB-encoded codes / 255
    srgb = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)
    np.testing.assert_allclose(stored, srgb, atol=0.5 / 255 + 1e-6)
    metal_png = read_pixels(out / "p_metallic.png")
    assert metal_png.shape[2] == 1  # linear grey
    np.testing.assert_allclose(metal_png, read_map(base_exr / "p_metallic.exr", "metallic"), atol=0.5 / 255 + 1e-6)


def test_directx_still_flips_the_normal_in_the_metal_rough_workflow(tmp_path, model):
    photo = random_photo(tmp_path / "p.png")
    for convention in ("opengl", "directx"):
        result = invoke(str(photo), "--model", str(model), "-o", str(tmp_path / convention), "--format", "exr32",
                        "--workflow", "metal-rough", "--maps", "height", "--normal-convention", convention)
        assert result.exit_code == 0, result.stderr
    gl = read_pixels(tmp_path / "opengl" / "p_normal.exr")
    dx = read_pixels(tmp_path / "directx" / "p_normal.exr")
    np.testing.assert_allclose(dx[..., 1], -gl[..., 1], atol=1e-6)
    for name in ("basecolor", "orm", "height"):  # nothing else changes
        np.testing.assert_array_equal(read_pixels(tmp_path / "directx" / f"p_{name}.exr"),
                                      read_pixels(tmp_path / "opengl" / f"p_{name}.exr"))


@pytest.mark.parametrize("fmt, ext, dtype", [("png", "png", "uint16"), ("png16", "png", "uint16"),
                                             ("tiff", "tif", "uint16"), ("exr", "exr", "float"),
                                             ("exr32", "exr", "float")])
@pytest.mark.parametrize("seamless", [False, True])
def test_height_file_depth_scale_and_values(tmp_path, model, fmt, ext, dtype, seamless):
    photo = random_photo(tmp_path / "p.png", 36, 44)
    out = tmp_path / "out"
    result = invoke(str(photo), "--model", str(model), "-o", str(out), "--maps", "height", "--format", fmt,
                    *(["--seamless"] if seamless else []))
    assert result.exit_code == 0, result.stderr
    path = out / f"p_height.{ext}"
    assert sorted(p.name for p in out.iterdir()) == [path.name]
    spec = oiio.ImageInput.open(str(path)).spec()
    assert spec.nchannels == 1 and str(spec.format) == dtype  # 16-bit / float whatever the format
    meta = read_metadata(path)
    scale, offset = float(meta[HEIGHT_SCALE_KEY]), float(meta[HEIGHT_OFFSET_KEY])
    assert meta["surfacenet:height_unit"] == "pixel pitch"
    value = read_map(path, "height")[..., 0]
    expected = height_from_normals(expected_maps(oiio.ImageBuf(str(photo)).get_pixels(oiio.UINT8))["normal"],
                                   seamless=seamless)
    assert scale == pytest.approx(np.ptp(expected), rel=1e-4)
    # z = value * scale + offset, to 16-bit quantisation (half a code of the scale).
    np.testing.assert_allclose(value * scale + offset, expected, atol=scale * (0.5 / 65535 + 1e-6))


@pytest.mark.parametrize("args", [["--maps", "albedo"], ["--maps", "basecolor,ao"], ["--maps", ","]])
def test_bad_map_names_are_one_line_usage_errors(tmp_path, model, args):
    result = invoke(str(random_photo(tmp_path / "p.png")), "--model", str(model), *args)
    assert result.exit_code == 2
    error_lines = [line for line in result.stderr.splitlines() if "valid maps" in line]
    assert len(error_lines) == 1
    assert "valid maps: " + ", ".join(OUTPUT_MAP_NAMES) in error_lines[0]
    assert not any(tmp_path.glob("p_*"))


def test_bad_workflow_is_a_usage_error(tmp_path, model):
    result = invoke(str(random_photo(tmp_path / "p.png")), "--model", str(model), "--workflow", "gltf")
    assert result.exit_code == 2
    assert "spec-rough" in result.stderr and "metal-rough" in result.stderr


def test_rescanning_a_folder_skips_derived_outputs(tmp_path, model):
    random_photo(tmp_path / "a.png")
    assert invoke(str(tmp_path), "--model", str(model), "--workflow", "metal-rough", "--maps", "height").exit_code == 0
    again = invoke(str(tmp_path), "--model", str(model), "--maps", "metallic", "--json")
    assert again.exit_code == 0, again.stderr
    assert [r["input"] for r in map(__import__("json").loads, again.stdout.splitlines())] == [str(tmp_path / "a.png")]
