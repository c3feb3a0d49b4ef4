"""Material files (glTF 2.0, MaterialX): geometry, references, and the formats' own validators.

The quad's frame is checked against the glTF definitions computed here in float64 (bitangent =
cross(N, T) * w, UV derivatives from the triangles); the files are checked by the Khronos glTF
validator (node, ``tools/gltf``) and by MaterialX's own reader, validator and GLSL generator.
Each validator is also shown a broken file, so a validator that accepts everything would fail.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from surfacenet_cli import material_files as mf
from surfacenet_cli.errors import ImageWriteError

ROOT = Path(__file__).resolve().parents[2]
VALIDATOR = ROOT / "tools" / "gltf" / "validate.js"
STEM = "wall 01"  # a space: URIs must be percent-encoded, MaterialX names sanitised

TEXTURES = {m: f"{STEM}_{m}.png" for m in ("basecolor", "orm", "normal", "metallic", "roughness")}


def write_png(path: Path, pixels: np.ndarray) -> None:
    pixels = np.ascontiguousarray(pixels, dtype=np.uint8)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    h, w, c = pixels.shape
    out = oiio.ImageOutput.create(str(path))
    assert out is not None and out.open(str(path), oiio.ImageSpec(w, h, c, "uint8")), oiio.geterror()
    assert out.write_image(pixels) and out.close()


def write_maps(folder: Path, stem: str = STEM) -> dict[str, str]:
    """Small PNG maps as a capture writes them (3-channel colour/ORM/normal, 1-channel data)."""
    rng = np.random.default_rng(0)
    write_png(folder / f"{stem}_basecolor.png", rng.integers(0, 256, (16, 24, 3)))
    write_png(folder / f"{stem}_orm.png", rng.integers(0, 256, (16, 24, 3)))
    write_png(folder / f"{stem}_normal.png", np.tile(np.array([128, 128, 255]), (16, 24, 1)))
    write_png(folder / f"{stem}_metallic.png", rng.integers(0, 256, (16, 24)))
    write_png(folder / f"{stem}_roughness.png", rng.integers(0, 256, (16, 24)))
    return {m: f"{stem}_{m}.png" for m in TEXTURES}


# --- the quad ---------------------------------------------------------------------------------------


def test_quad_frame_matches_the_gltf_definitions():
    q = {k: np.asarray(v, np.float64) for k, v in mf.quad_mesh().items()}
    pos, uv, idx = q["positions"], q["texcoords"], q["indices"].astype(int).reshape(-1, 3)
    assert pos.shape == (4, 3) and np.all(pos[:, 2] == 0) and np.abs(pos[:, :2]).max() == 0.5
    for tri in idx:
        # Counter-clockwise seen from +Z: the geometric normal is the vertex normal.
        e1, e2 = pos[tri[1]] - pos[tri[0]], pos[tri[2]] - pos[tri[0]]
        face = np.cross(e1, e2)
        np.testing.assert_allclose(face / np.linalg.norm(face), q["normals"][tri[0]])
        # Solve [e1 e2] = [dP/du dP/dv] [du; dv] for the surface derivatives.
        duv = np.stack([uv[tri[1]] - uv[tri[0]], uv[tri[2]] - uv[tri[0]]])
        dp = np.linalg.solve(duv, np.stack([e1, e2]))
        np.testing.assert_allclose(dp[0], q["tangents"][tri[0], :3], atol=1e-12)  # tangent = dP/du
        # glTF's v grows downwards in the image, so the image's up is -dP/dv: the bitangent.
        bitangent = np.cross(q["normals"][tri[0]], q["tangents"][tri[0], :3]) * q["tangents"][tri[0], 3]
        np.testing.assert_allclose(-dp[1], bitangent, atol=1e-12)
        np.testing.assert_allclose(bitangent, [0, 1, 0])  # +Y: the OpenGL normal map's green
    # The image's top-left corner (u, v) = (0, 0) sits at the quad's top-left (-x, +y).
    top_left = np.flatnonzero(np.all(uv == 0, axis=1))
    assert top_left.size == 1 and tuple(pos[top_left[0], :2]) == (-0.5, 0.5)


def test_gltf_buffer_decodes_to_the_quad():
    doc = mf.gltf_document(STEM, TEXTURES)
    uri = doc["buffers"][0]["uri"]
    prefix = "data:application/octet-stream;base64,"
    assert uri.startswith(prefix)
    data = base64.b64decode(uri[len(prefix):])
    assert len(data) == doc["buffers"][0]["byteLength"]
    quad = mf.quad_mesh()
    dtypes = {5126: "<f4", 5123: "<u2"}
    widths = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
    prim = doc["meshes"][0]["primitives"][0]
    for key, accessor in [*prim["attributes"].items(), ("indices", prim["indices"])]:
        acc = doc["accessors"][accessor]
        view = doc["bufferViews"][acc["bufferView"]]
        assert view["byteOffset"] % 4 == 0
        values = np.frombuffer(data, dtypes[acc["componentType"]], acc["count"] * widths[acc["type"]],
                               view["byteOffset"]).reshape(acc["count"], -1)
        expected = {"POSITION": "positions", "NORMAL": "normals", "TANGENT": "tangents",
                    "TEXCOORD_0": "texcoords", "indices": "indices"}[key]
        np.testing.assert_array_equal(values.squeeze(), quad[expected])
        if key == "POSITION":
            assert acc["min"] == values.min(axis=0).tolist() and acc["max"] == values.max(axis=0).tolist()


def test_gltf_material_slots_reference_the_right_maps():
    doc = mf.gltf_document(STEM, TEXTURES)
    material = doc["materials"][0]
    uri = [doc["images"][t["source"]]["uri"] for t in doc["textures"]]

    def image_of(slot):
        return uri[slot["index"]]

    pbr = material["pbrMetallicRoughness"]
    assert image_of(pbr["baseColorTexture"]) == "wall%2001_basecolor.png"
    assert image_of(pbr["metallicRoughnessTexture"]) == "wall%2001_orm.png"
    assert image_of(material["occlusionTexture"]) == "wall%2001_orm.png"
    assert image_of(material["normalTexture"]) == "wall%2001_normal.png"
    assert pbr["metallicFactor"] == pbr["roughnessFactor"] == 1.0
    assert all(i["mimeType"] == "image/png" for i in doc["images"])


def test_gltf_refuses_textures_it_cannot_hold():
    with pytest.raises(ValueError, match=r"wall 01_orm\.exr: glTF 2\.0 textures must be PNG or JPEG"):
        mf.gltf_document(STEM, {**TEXTURES, "orm": f"{STEM}_orm.exr"})
    with pytest.raises(ValueError, match="missing: normal"):
        mf.gltf_document(STEM, {k: v for k, v in TEXTURES.items() if k != "normal"})
    assert mf.gltf_document(STEM, {**TEXTURES, "basecolor": "b.JPG"})["images"][0]["mimeType"] == "image/jpeg"


# --- the Khronos validator --------------------------------------------------------------------------


def run_validator(path: Path) -> tuple[int, dict | None]:
    if shutil.which("node") is None:
        pytest.skip("node is not installed: the Khronos glTF validator (tools/gltf) cannot run")
    if not (VALIDATOR.parent / "node_modules" / "gltf-validator").is_dir():
        pytest.fail("the glTF validator is not installed: run `make install` (npm ci in tools/gltf)")
    done = subprocess.run(["node", str(VALIDATOR), str(path)], capture_output=True, text=True, timeout=120)
    assert done.returncode in (0, 1), done.stderr
    return done.returncode, json.loads(done.stdout)


def test_gltf_passes_the_khronos_validator(tmp_path):
    textures = write_maps(tmp_path)
    target = tmp_path / f"{STEM}.gltf"
    mf.write_gltf(target, STEM, textures)
    rc, report = run_validator(target)
    issues = report["issues"]
    assert rc == 0 and issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]
    info = report["info"]
    assert info["materialCount"] == 1 and info["totalTriangleCount"] == 2 and info["hasTextures"]
    loaded = {r["uri"]: r["image"] for r in info["resources"] if r["pointer"].startswith("/images/")}
    # The validator opened every texture (it reads their headers): the relative URIs resolve.
    assert sorted(loaded) == sorted(f"wall%2001_{m}.png" for m in mf.GLTF_MAPS)
    assert all(image["width"] == 24 and image["height"] == 16 for image in loaded.values())


def test_khronos_validator_catches_a_broken_file(tmp_path):
    write_maps(tmp_path)
    doc = mf.gltf_document(STEM, {**TEXTURES, "normal": "missing_normal.png"})
    doc["accessors"][0]["max"] = [0.1, 0.1, 0.0]  # wrong bounds
    target = tmp_path / "broken.gltf"
    target.write_text(json.dumps(doc))
    rc, report = run_validator(target)
    codes = {m["code"] for m in report["issues"]["messages"]}
    assert rc == 1 and {"ACCESSOR_MAX_MISMATCH", "IO_ERROR"} <= codes, codes


# --- MaterialX --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mx():
    return pytest.importorskip("MaterialX", reason="MaterialX is a test extra: pip install -e '.[test]'")


def load_mtlx(mx, path: Path):
    doc = mx.createDocument()
    mx.readFromXmlFile(doc, str(path))
    library = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), library)
    doc.importLibrary(library)
    return doc


def test_mtlx_is_valid_materialx(mx, tmp_path):
    textures = write_maps(tmp_path)
    target = tmp_path / f"{STEM}.mtlx"
    mf.write_mtlx(target, STEM, textures)
    doc = load_mtlx(mx, target)
    ok, message = doc.validate()
    assert ok, message
    (material,) = doc.getMaterialNodes()
    assert material.getName() == "M_wall_01"
    shader = material.getInput("surfaceshader").getConnectedNode()
    assert shader.getCategory() == "standard_surface"

    def upstream_image(port):
        node = shader.getInput(port).getConnectedOutput().getConnectedNode()
        return node

    files = {}
    for port in ("base_color", "metalness", "specular_roughness"):
        image = upstream_image(port)
        assert image.getCategory() == "image"
        file_input = image.getInput("file")
        files[port] = (file_input.getValueString(), file_input.getColorSpace(), image.getType())
    assert files == {
        "base_color": ("wall 01_basecolor.png", "srgb_texture", "color3"),
        "metalness": ("wall 01_metallic.png", "raw", "float"),
        "specular_roughness": ("wall 01_roughness.png", "raw", "float"),
    }
    normalmap = upstream_image("normal")
    assert normalmap.getCategory() == "normalmap"
    normal_image = normalmap.getInput("in").getConnectedNode()
    assert normal_image.getInput("file").getValueString() == "wall 01_normal.png"
    assert normal_image.getInput("file").getColorSpace() == "raw" and normal_image.getType() == "vector3"
    # Every referenced file exists beside the document.
    for node in doc.getNodeGraphs()[0].getNodes("image"):
        assert (tmp_path / node.getInputValue("file")).is_file()


def test_mtlx_generates_a_shader_with_one_srgb_decode(mx, tmp_path):
    """MaterialX's GLSL generator compiles the graph, converting the base colour (only) from sRGB."""
    gen_glsl = pytest.importorskip("MaterialX.PyMaterialXGenGlsl")
    gen_shader = pytest.importorskip("MaterialX.PyMaterialXGenShader")
    target = tmp_path / f"{STEM}.mtlx"
    mf.write_mtlx(target, STEM, write_maps(tmp_path))
    doc = load_mtlx(mx, target)
    generator = gen_glsl.GlslShaderGenerator.create()
    context = gen_shader.GenContext(generator)
    context.registerSourceCodeSearchPath(mx.getDefaultDataSearchPath())
    cms = gen_shader.DefaultColorManagementSystem.create(generator.getTarget())
    cms.loadLibrary(doc)
    generator.setColorManagementSystem(cms)
    shader = generator.generate("material", doc.getMaterialNodes()[0], context)
    source = shader.getSourceCode(gen_shader.PIXEL_STAGE)
    calls = [line.strip() for line in source.splitlines() if line.startswith("    ") and line.rstrip().endswith(");")]
    converted = [c for c in calls if "_to_lin_rec709" in c]
    # One colour conversion, sRGB -> linear, of the base colour image's output only.
    assert len(converted) == 1 and converted[0].startswith("NG_srgb_texture_to_lin_rec709_color3(basecolor_image_out,")
    (surface,) = [c for c in calls if c.startswith("NG_standard_surface_surfaceshader")]
    # The data maps reach the shader as read; the normal through the normalmap node.
    for value in ("basecolor_image_out_cm_out", "metallic_image_out", "roughness_image_out", "normalmap_out"):
        assert f" {value}," in surface


def test_materialx_validator_catches_a_broken_file(mx, tmp_path):
    target = tmp_path / "broken.mtlx"
    target.write_text(mf.mtlx_document(STEM, TEXTURES).replace('type="vector3" nodename="normalmap"',
                                                               'type="color3" nodename="normalmap"'))
    ok, message = load_mtlx(mx, target).validate()
    assert not ok and "normal_output" in message


def test_mtlx_names_are_valid_for_any_stem(mx):
    for stem in ("2024 scan", "façade-01", "a.b"):
        doc = mx.createDocument()
        mx.readFromXmlString(doc, mf.mtlx_document(stem, TEXTURES))
        assert all(mx.isValidName(e.getName()) for e in doc.traverseTree())


# --- registry and writing ---------------------------------------------------------------------------


def test_registry_names_and_parsing():
    assert mf.MATERIAL_NAMES == ("gltf", "mtlx")
    assert mf.parse_materials("mtlx, gltf,mtlx") == ("gltf", "mtlx")
    assert mf.parse_materials("") == ()
    with pytest.raises(ValueError, match=r"unknown material file 'usd'; valid: gltf, mtlx"):
        mf.parse_materials("gltf,usd")
    with pytest.raises(ValueError, match="valid: gltf, mtlx"):
        mf.write_material("fbx", "x.fbx", STEM, TEXTURES)
    assert mf.material_maps(("gltf", "mtlx")) == ("basecolor", "orm", "normal", "metallic", "roughness")
    assert mf.material_maps(("mtlx",)) == mf.MTLX_MAPS
    assert mf.material_filename(STEM, "gltf") == "wall 01.gltf"


@pytest.mark.parametrize("name", mf.MATERIAL_NAMES)
def test_writers_are_atomic(tmp_path, name, monkeypatch):
    target = tmp_path / mf.material_filename(STEM, name)
    target.write_text("previous")
    # A writer that fails half-way (disk full) leaves the previous file and no temporary file.
    real_open = open

    def failing_open(path, *args, **kwargs):
        if os.path.basename(path).startswith("."):
            raise OSError(28, "No space left on device")
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr("builtins.open", failing_open)
    with pytest.raises(ImageWriteError, match=rf"{target}: cannot write \(No space left on device\)"):
        mf.write_material(name, target, STEM, TEXTURES)
    monkeypatch.undo()
    assert target.read_text() == "previous" and sorted(p.name for p in tmp_path.iterdir()) == [target.name]
    mf.write_material(name, target, STEM, TEXTURES)
    assert target.read_text() != "previous" and sorted(p.name for p in tmp_path.iterdir()) == [target.name]


def test_writer_errors_name_the_file(tmp_path):
    with pytest.raises(ImageWriteError, match=r"x\.gltf: .*glTF 2\.0 textures must be PNG or JPEG"):
        mf.write_gltf(tmp_path / "x.gltf", STEM, {**TEXTURES, "basecolor": "b.exr"})
    with pytest.raises(ImageWriteError, match=r"nowhere.*x\.mtlx: cannot write"):
        mf.write_mtlx(tmp_path / "nowhere" / "x.mtlx", STEM, TEXTURES)
    assert not any(tmp_path.iterdir())
