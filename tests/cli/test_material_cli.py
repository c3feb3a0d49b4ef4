"""``surfacenet capture --material gltf,mtlx``: the files, the maps they imply, PNG textures for EXR runs.

The material files of a real capture are checked by the formats' own tools (the Khronos glTF
validator, MaterialX), and, when Blender is installed, loaded and rendered by Blender from a
capture of an example photo with the shipped model (slow).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from blender_tools import require_blender, run_blender_check
from cli_helpers import random_photo
from test_capture_cli import invoke, records
from test_material_files import load_mtlx, run_validator

from surfacenet_cli.io import read_map

ROOT = Path(__file__).resolve().parents[2]
SPEC_ROUGH = ["diffuse", "normal", "roughness", "specular"]
MATERIAL_MAPS = ["basecolor", "metallic", "normal", "orm", "roughness"]  # what gltf + mtlx reference


def gltf_uris(path: Path) -> list[str]:
    return [image["uri"] for image in json.loads(path.read_text())["images"]]


def test_material_adds_the_maps_it_references(tmp_path, model):
    photo = random_photo(tmp_path / "wall.png")
    out = tmp_path / "out"
    result = invoke(str(photo), "--model", str(model), "-o", str(out), "--material", "gltf,mtlx", "--json")
    assert result.exit_code == 0, result.stderr
    expected_maps = sorted(set(SPEC_ROUGH) | set(MATERIAL_MAPS))
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [f"wall_{m}.png" for m in expected_maps] + ["wall.gltf", "wall.mtlx"])
    (record,) = records(result)
    assert record["outputs"]["gltf"] == str(out / "wall.gltf") and record["outputs"]["mtlx"] == str(out / "wall.mtlx")
    assert sorted(gltf_uris(out / "wall.gltf")) == ["wall_basecolor.png", "wall_normal.png", "wall_orm.png"]


def test_captured_material_files_pass_their_validators(tmp_path, model):
    mx = pytest.importorskip("MaterialX")
    photo = random_photo(tmp_path / "my wall.png")
    out = tmp_path / "out"
    result = invoke(str(photo), "--model", str(model), "-o", str(out), "--material", "gltf,mtlx",
                    "--workflow", "metal-rough")
    assert result.exit_code == 0, result.stderr
    rc, report = run_validator(out / "my wall.gltf")
    assert rc == 0 and report["issues"]["numErrors"] == 0 and report["issues"]["numWarnings"] == 0, report["issues"]
    ok, message = load_mtlx(mx, out / "my wall.mtlx").validate()
    assert ok, message


def test_exr_capture_adds_png_textures_for_the_material(tmp_path, model):
    photo = random_photo(tmp_path / "wall.png")
    out = tmp_path / "out"
    result = invoke(str(photo), "--model", str(model), "-o", str(out), "--format", "exr", "--material", "gltf",
                    "--maps", "roughness", "--json")
    assert result.exit_code == 0, result.stderr
    # The EXR maps asked for (roughness) and implied (basecolor, normal, orm), and an 8-bit PNG of each
    # map the glTF references, since glTF textures are PNG or JPEG.
    pngs = ["basecolor", "normal", "orm"]
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [f"wall_{m}.exr" for m in ["basecolor", "normal", "orm", "roughness"]]
        + [f"wall_{m}.png" for m in pngs] + ["wall.gltf"])
    assert sorted(gltf_uris(out / "wall.gltf")) == sorted(f"wall_{m}.png" for m in pngs)
    (record,) = records(result)
    assert record["outputs"]["basecolor_png"] == str(out / "wall_basecolor.png")
    for name in pngs:
        # The same values up to 8-bit quantisation: half a code step is at most 0.0045 in linear
        # (the sRGB decoding's slope is at most 2.3), plus the half float's rounding.
        np.testing.assert_allclose(read_map(out / f"wall_{name}.png", name), read_map(out / f"wall_{name}.exr", name),
                                   atol=0.01, err_msg=name)


def test_a_failed_material_file_leaves_nothing_behind(tmp_path, model):
    photo = random_photo(tmp_path / "wall.png")
    out = tmp_path / "out"
    (out / "wall.mtlx").mkdir(parents=True)  # in the way of the MaterialX file
    result = invoke(str(photo), "--model", str(model), "-o", str(out), "--material", "gltf,mtlx")
    assert result.exit_code == 1 and f"{out / 'wall.mtlx'}: a folder of that name exists" in result.stderr
    assert sorted(p.name for p in out.iterdir()) == ["wall.mtlx"]  # no map, no .gltf, no temporary file


def test_material_options_errors(tmp_path, model):
    photo = random_photo(tmp_path / "wall.png")
    result = invoke(str(photo), "--model", str(model), "--material", "gltf,usd")
    assert result.exit_code == 2 and "unknown material file 'usd'; valid: gltf, mtlx" in result.stderr
    result = invoke(str(photo), "--model", str(model), "--material", "gltf", "--normal-convention", "directx")
    assert result.exit_code == 2
    assert "--material needs OpenGL normal maps" in result.stderr and "Traceback" not in result.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["wall.png"]


def test_skip_existing_counts_the_material_files(tmp_path, model):
    photo = random_photo(tmp_path / "wall.png")
    out = tmp_path / "out"
    args = (str(photo), "--model", str(model), "-o", str(out), "--material", "gltf", "--skip-existing", "--json")
    assert records(invoke(*args))[0]["status"] == "ok"
    assert records(invoke(*args))[0]["status"] == "skipped"
    (out / "wall.gltf").unlink()
    assert records(invoke(*args))[0]["status"] == "ok" and (out / "wall.gltf").is_file()


@pytest.mark.slow
def test_blender_renders_a_capture_of_an_example_photo(tmp_path, run_cli):
    blender = require_blender()
    out = tmp_path / "out"
    capture = run_cli("capture", str(ROOT / "examples" / "photos" / "painted_planks.png"), "-o", str(out),
                      "--material", "gltf", "--model", str(ROOT / "models" / "surfacenet-compact.onnx"), "-q")
    assert capture.returncode == 0, capture.stderr
    rc, report, stderr = run_blender_check(blender, out / "painted_planks.gltf", "--render", str(out / "preview.png"))
    assert rc == 0 and report["ok"], (report, stderr[-2000:])
    assert report["render"]["size"] == [128, 128] and (out / "preview.png").is_file()
