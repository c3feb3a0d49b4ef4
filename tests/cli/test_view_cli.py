"""``surfacenet view``: which files it reads, what the page carries, bad input, --serve, --open.

The browser itself is in test_view_browser.py. Captures here are real ``surfacenet capture``
runs with the tiny per-pixel test model, or maps written with the package's own writers where a
test needs control over the metadata (a flash estimate) or a broken file.
"""

from __future__ import annotations

import base64
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import TORCH_BLOCKER, random_photo, write_photo
from click.testing import CliRunner

from surfacenet_cli import view as view_module
from surfacenet_cli.cli import main
from surfacenet_cli.io import write_map
from surfacenet_cli.material_files import write_gltf

ROOT = Path(__file__).resolve().parents[2]
BUNDLE_PRESENT = view_module._CHECKOUT_BUNDLE.is_file() or (view_module._ASSETS / view_module.BUNDLE_NAME).is_file()
needs_bundle = pytest.mark.skipif(not BUNDLE_PRESENT, reason="the viewer's three.js bundle is not built: "
                                  "make install (npm ci and npm run build in tools/viewer)")


@pytest.fixture
def fake_bundle(monkeypatch, tmp_path_factory):
    """A stand-in three.js bundle, so that tests of what is read and written need no npm."""
    path = tmp_path_factory.mktemp("bundle") / "three.iife.js"
    path.write_text("var THREE = {}; // test stand-in </script> must be escaped\n")
    monkeypatch.setattr(view_module, "find_three_bundle", lambda: path)
    return path


def invoke_view(*args: str):
    return CliRunner().invoke(main, ["view", *args])


def capture(model: Path, photo: Path, out: Path | None = None, *extra: str) -> None:
    args = ["capture", str(photo), "--model", str(model), "--workflow", "metal-rough", "--material", "gltf",
            "--quiet", *extra]
    if out is not None:
        args += ["-o", str(out)]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.stderr


def page_config(page: Path) -> dict:
    text = page.read_text(encoding="utf-8")
    match = re.search(r'<script type="application/json" id="surfacenet-config">(.*?)</script>', text, re.S)
    assert match, "no config in the page"
    return json.loads(match.group(1))


def data_bytes(uri: str) -> bytes:
    header, payload = uri.split(",", 1)
    assert header.startswith("data:") and header.endswith(";base64")
    return base64.b64decode(payload)


def synthetic_capture(folder: Path, stem: str = "tile", *, width: int = 48, height: int = 32,
                      metadata: dict | None = None) -> Path:
    """basecolor/normal/orm PNGs written by the package's writers, and the .gltf naming them."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(3)
    normal = np.dstack([rng.uniform(-0.2, 0.2, (height, width, 2)), np.ones((height, width, 1))])
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    maps = {"basecolor": rng.uniform(0.1, 0.8, (height, width, 3)), "normal": normal,
            "orm": np.dstack([np.ones((height, width)), rng.uniform(0.2, 0.9, (height, width)),
                              np.zeros((height, width))])}
    for name, values in maps.items():
        write_map(folder / f"{stem}_{name}.png", name, values.astype(np.float32), fmt="png", metadata=metadata)
    write_gltf(folder / f"{stem}.gltf", stem, {m: f"{stem}_{m}.png" for m in maps})
    return folder / stem


# --- what the page carries ----------------------------------------------------------------------


def test_view_writes_one_self_contained_page(tmp_path, model, fake_bundle):
    photo = random_photo(tmp_path / "wall.png", height=40, width=56)
    capture(model, photo)  # maps beside the photo: view finds the photo by the maps' metadata
    result = invoke_view(str(tmp_path / "wall"))
    assert result.exit_code == 0, result.stderr
    page = tmp_path / "wall.view.html"
    assert result.stderr.strip() == f"wrote {page}"
    config = page_config(page)
    assert config["name"] == "wall" and (config["width"], config["height"]) == (56, 40)
    # The renderer's maps are exactly the files the .gltf names, with their colour handling.
    gltf = json.loads((tmp_path / "wall.gltf").read_text())
    assert sorted(config["maps"]) == ["basecolor", "normal", "orm"]
    for slot, image in zip(("basecolor", "orm", "normal"), gltf["images"], strict=True):
        assert config["maps"][slot]["file"] == image["uri"]
        assert data_bytes(config["maps"][slot]["uri"]) == (tmp_path / image["uri"]).read_bytes()
    assert {k: v["colour"] for k, v in config["maps"].items()} == {"basecolor": "srgb", "normal": "data", "orm": "data"}
    strip = {entry["name"]: entry for entry in config["strip"]}
    assert set(strip) == {"basecolor", "normal", "roughness", "metallic", "orm"}
    assert strip["basecolor"]["colour"] == "sRGB" and strip["roughness"]["colour"] == "non-colour data"
    (shown,) = config["photos"]
    assert shown["name"] == "wall.png" and data_bytes(shown["uri"]) == photo.read_bytes()
    assert (shown["width"], shown["height"]) == (56, 40)
    assert "Neutral" in config["tone_mapping"]


def test_the_page_loads_nothing_from_outside(tmp_path, model, fake_bundle):
    photo = random_photo(tmp_path / "wall.png")
    capture(model, photo)
    assert invoke_view(str(tmp_path / "wall.gltf")).exit_code == 0
    text = (tmp_path / "wall.view.html").read_text(encoding="utf-8")
    assert "default-src 'none'" in text  # the page's CSP forbids every fetch
    # Outside the inline scripts, no element points anywhere but at data: URIs.
    markup = re.sub(r"<script\b[^>]*>.*?</script>", "<script></script>", text, flags=re.S)
    assert not re.findall(r"""(?:src|href)\s*=\s*["'](?!data:)""", markup)
    assert "<script src" not in text and "<link" not in text
    # The bundle's "</script>" was escaped: the page has exactly its three script elements
    # (the material's JSON, three.js, the page's script).
    assert len(re.findall(r"<script\b", text)) == 3
    assert "test stand-in <\\/script>" in text


def test_view_names_a_capture_by_stem_gltf_or_folder_and_writes_where_told(tmp_path, model, fake_bundle):
    out = tmp_path / "out"
    capture(model, random_photo(tmp_path / "p.png"), out)
    pages = []
    for target in (out / "p", out / "p.gltf", out):
        result = invoke_view(str(target), "-o", str(tmp_path / f"page{len(pages)}.html"))
        assert result.exit_code == 0, result.stderr
        pages.append(page_config(tmp_path / f"page{len(pages)}.html"))
    assert pages[0]["maps"] == pages[1]["maps"] == pages[2]["maps"]
    assert not (out / "p.view.html").exists()


def test_a_photo_not_beside_the_maps_is_a_warning_or_given_with_input(tmp_path, model, fake_bundle):
    photo = random_photo(tmp_path / "p.png")
    out = tmp_path / "out"
    capture(model, photo, out)
    result = invoke_view(str(out / "p"))
    assert result.exit_code == 0
    assert f"warning: {out / 'p.png'}: the photo the maps were made from is not there" in result.stderr
    assert page_config(out / "p.view.html")["photos"][0]["uri"] is None
    result = invoke_view(str(out / "p"), "--input", str(photo))
    assert result.exit_code == 0 and "warning" not in result.stderr
    assert data_bytes(page_config(out / "p.view.html")["photos"][0]["uri"]) == photo.read_bytes()


def test_capture_flash_metadata_places_the_light_and_camera(tmp_path, fake_bundle):
    # Foot point at column 12, row 8 of a 48 x 32 capture, 30 px up.
    stem = synthetic_capture(tmp_path, metadata={"source": "gone.png",
                                                "flash": "x=12.0,y=8.0,height=30.0,confidence=0.9"})
    result = invoke_view(str(stem))
    assert result.exit_code == 0, result.stderr
    (photo,) = page_config(tmp_path / "tile.view.html")["photos"]
    # Plane widths: x = 12/48 - 1/2, y = (16 - 8)/48 (up), height 30/48.
    assert photo["light"] == pytest.approx([12 / 48 - 0.5, 8 / 48, 30 / 48])
    assert photo["camera"] == pytest.approx([0, 0, 30 / 48])
    # The camera's vertical field of view just covers the plane (32/48 high) from 30/48 up.
    assert math.tan(math.radians(photo["fov_deg"]) / 2) == pytest.approx((32 / 48) / 2 / (30 / 48))
    assert photo["light_source"] == "flash: capture's estimate (confidence 0.90)"
    assert photo["uri"] is None and photo["exposure"] == 1.0


def test_without_a_flash_estimate_the_flash_is_assumed_over_the_centre(tmp_path, fake_bundle):
    from surfacenet_cli.light import HEIGHT_PRIOR

    stem = synthetic_capture(tmp_path, metadata={"flash": "none"})
    assert invoke_view(str(stem)).exit_code == 0
    (photo,) = page_config(tmp_path / "tile.view.html")["photos"]
    assert photo["light"] == pytest.approx([0, 0, HEIGHT_PRIOR[0]])  # 0.75 long sides = 0.75 widths here
    assert photo["light_source"] == "flash: not known; assumed over the centre"


def test_capture_set_record_gives_the_photos_cameras_and_lights(tmp_path, fake_bundle):
    synthetic_capture(tmp_path, "set")
    write_photo(tmp_path / "IMG_1.png", np.full((30, 40, 3), 128, np.uint8))
    record = {"size_cm": 20.0, "solver": {"iterations": 12}, "photos": [
        {"file": "IMG_1.png", "camera_cm": [0, 0, 40], "light_cm": [2, 0, 40], "exposure": 1.5,
         "residual": 0.01},
        {"file": "IMG_2.png", "camera_cm": [10, -5, 30], "light_cm": [10, -5, 30], "excluded": True,
         "fov_deg": 50.0}]}
    (tmp_path / "set.fit.json").write_text(json.dumps(record))
    result = invoke_view(str(tmp_path / "set.fit.json"))
    assert result.exit_code == 0, result.stderr
    assert f"warning: {tmp_path / 'set.fit.json'}: photo {tmp_path / 'IMG_2.png'} is not there" in result.stderr
    first, second = page_config(tmp_path / "set.view.html")["photos"]
    assert first["camera"] == pytest.approx([0, 0, 2]) and first["light"] == pytest.approx([0.1, 0, 2])
    assert (first["exposure"], first["excluded"], first["width"], first["height"]) == (1.5, False, 40, 30)
    # No field of view given: the one that just covers the plane (1 wide) from 2 widths away.
    # Its render has the photo's aspect (40 x 30): the plane's width (1) fits, so half the height
    # seen is 0.5 * 30/40 = 0.375 (more than the plane's 32/48 / 2).
    assert math.tan(math.radians(first["fov_deg"]) / 2) == pytest.approx(0.375 / 2)
    assert data_bytes(first["uri"]) == (tmp_path / "IMG_1.png").read_bytes()
    assert second["excluded"] is True and second["uri"] is None and second["fov_deg"] == 50.0
    assert second["camera"] == pytest.approx([0.5, -0.25, 1.5])


def test_a_fitted_flash_power_sets_the_renders_brightness(tmp_path):
    # capture-set's model: photo = exposure * power_cm2 * (albedo / pi) * cos / d_cm^2. The page's
    # light (intensity exposure_page * pi * d_widths^2, decay 2) gives a white Lambertian facing it
    # exposure_page, so a white facing the flash at d_cm renders as exposure * power_cm2 / (pi * d_cm^2).
    record = {"size_cm": 12.0, "light": {"power_cm2": 900.0, "model": "..."}, "photos": [
        {"file": "a.png", "camera_cm": [0, 0, 30], "light_cm": [0, 0, 30], "exposure": 0.8},
        {"file": "b.png", "camera_cm": [3, 4, 25], "light_cm": [3.8, 4, 25], "exposure": 1.25}]}
    (tmp_path / "s.fit.json").write_text(json.dumps(record))
    _, photos = view_module.read_fit(tmp_path / "s.fit.json")
    assert photos[0]["exposure"] == pytest.approx(0.8 * 900.0 / (math.pi * 900.0))
    assert photos[1]["exposure"] == pytest.approx(1.25 * 900.0 / (math.pi * (3.8 ** 2 + 16 + 625)))
    record["light"]["power_cm2"] = -1
    (tmp_path / "s.fit.json").write_text(json.dumps(record))
    with pytest.raises(view_module.InputError, match="light.power_cm2 must be a positive number"):
        view_module.read_fit(tmp_path / "s.fit.json")


def test_lambertian_exposure_matches_a_photo_rendered_by_the_inverse_square_law():
    # A 6 x 4 material under a light 0.3 widths up over (0.1, -0.05): each pixel centre's
    # irradiance from intensity pi * d^2, cosine over distance squared, computed point by point.
    rng = np.random.default_rng(0)
    albedo = rng.uniform(0.1, 0.9, (4, 6, 3))
    light = np.array([0.1, -0.05, 0.3])
    photo = np.zeros_like(albedo)
    for i in range(4):
        for j in range(6):
            point = np.array([(j + 0.5) / 6 - 0.5, (2 - (i + 0.5)) / 6, 0.0])
            to_light = light - point
            distance = np.linalg.norm(to_light)
            irradiance = np.pi * light @ light * (to_light[2] / distance) / distance ** 2
            photo[i, j] = 0.7 * albedo[i, j] * irradiance / np.pi
    assert view_module.lambertian_exposure(photo, albedo, tuple(light)) == pytest.approx(0.7, rel=1e-9)
    assert view_module.lambertian_exposure(photo, np.zeros_like(albedo), tuple(light)) == 1.0


@pytest.mark.parametrize("text, expected", [
    ("x=1.5,y=2,height=30,confidence=0.8", {"x": 1.5, "y": 2.0, "height": 30.0, "confidence": 0.8}),
    ("none", None), ("None", None)])
def test_parse_flash(text, expected):
    assert view_module.parse_flash(text) == expected


@pytest.mark.parametrize("text", ["x=1,y=2", "x=1,y=2,height=0", "x=a,y=2,height=3", "height"])
def test_parse_flash_refuses_malformed_values(text):
    with pytest.raises(ValueError):
        view_module.parse_flash(text)


# --- bad input: one line naming the file, exit status 1 ------------------------------------------


def assert_one_line_error(result, *parts: str) -> None:
    assert result.exit_code == 1, (result.exit_code, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.output
    for part in parts:
        assert part in lines[0], (part, lines[0])


def test_a_folder_without_a_capture(tmp_path, fake_bundle):
    (tmp_path / "notes.txt").write_text("hello")
    assert_one_line_error(invoke_view(str(tmp_path)), str(tmp_path), "no capture in this folder")


def test_a_folder_with_two_captures_asks_for_one(tmp_path, fake_bundle):
    synthetic_capture(tmp_path, "a")
    synthetic_capture(tmp_path, "b")
    assert_one_line_error(invoke_view(str(tmp_path)), str(tmp_path), "2 captures", "(a, b)")


def test_a_stem_that_is_not_there(tmp_path, fake_bundle):
    assert_one_line_error(invoke_view(str(tmp_path / "nothing")), str(tmp_path / "nothing"), "no such capture")
    assert_one_line_error(invoke_view(str(tmp_path / "nope" / "x")), "is not a folder")


def test_a_missing_map(tmp_path, fake_bundle):
    stem = synthetic_capture(tmp_path)
    (tmp_path / "tile_orm.png").unlink()
    assert_one_line_error(invoke_view(str(stem)), str(tmp_path / "tile.gltf"), str(tmp_path / "tile_orm.png"),
                          "missing")
    (tmp_path / "tile.gltf").unlink()  # no .gltf: the maps by name, the ORM one still missing
    assert_one_line_error(invoke_view(str(stem)), str(tmp_path / "tile_orm.png"), "missing")
    assert not list(tmp_path.glob("*.html"))


def test_a_spec_rough_capture_says_to_use_metal_rough(tmp_path, model, fake_bundle):
    photo = random_photo(tmp_path / "p.png")
    result = CliRunner().invoke(main, ["capture", str(photo), "--model", str(model), "--quiet"])
    assert result.exit_code == 0
    assert_one_line_error(invoke_view(str(tmp_path / "p")), str(tmp_path / "p_basecolor.png"),
                          "--workflow metal-rough")


def test_a_gltf_that_is_not_ours(tmp_path, fake_bundle):
    synthetic_capture(tmp_path)
    doc = json.loads((tmp_path / "tile.gltf").read_text())
    doc["asset"]["generator"] = "Khronos glTF Blender I/O v4.2"
    (tmp_path / "tile.gltf").write_text(json.dumps(doc))
    assert_one_line_error(invoke_view(str(tmp_path / "tile.gltf")), str(tmp_path / "tile.gltf"),
                          "not a material file of surfacenet capture", "Blender")
    (tmp_path / "tile.gltf").write_text("{not json")
    assert_one_line_error(invoke_view(str(tmp_path / "tile.gltf")), str(tmp_path / "tile.gltf"), "not valid JSON")
    (tmp_path / "tile.gltf").write_bytes(b"glTF\x02\x00\x00\x00binary")
    assert_one_line_error(invoke_view(str(tmp_path / "tile.gltf")), str(tmp_path / "tile.gltf"))


@pytest.mark.parametrize("record, message", [
    ({"photos": [{"file": "a.png", "camera_cm": [0, 0, 1], "light_cm": [0, 0, 1]}]}, "size_cm must be a positive"),
    ({"size_cm": 10, "photos": []}, "photos must be a non-empty list"),
    ({"size_cm": 10, "photos": [{"file": "a.png", "light_cm": [0, 0, 1]}]}, "photos[0].camera_cm must be three"),
    ({"size_cm": 10, "photos": [{"file": "a.png", "camera_cm": [0, 0, 1], "light_cm": [0, 0, 1],
                                 "exposure": -1}]}, "photos[0].exposure must be a positive"),
    ({"size_cm": 10, "photos": [{"file": "a.png", "camera_cm": [0, 0, 1], "light_cm": [0, 0, 1],
                                 "excluded": "yes"}]}, "photos[0].excluded must be true or false"),
])
def test_a_malformed_capture_set_record(tmp_path, fake_bundle, record, message):
    synthetic_capture(tmp_path, "set")
    (tmp_path / "set.fit.json").write_text(json.dumps(record))
    assert_one_line_error(invoke_view(str(tmp_path / "set")), str(tmp_path / "set.fit.json"), message)


def test_input_is_refused_for_a_capture_set(tmp_path, fake_bundle):
    synthetic_capture(tmp_path, "set")
    (tmp_path / "set.fit.json").write_text(json.dumps(
        {"size_cm": 10, "photos": [{"file": "a.png", "camera_cm": [0, 0, 9], "light_cm": [0, 0, 9]}]}))
    photo = random_photo(tmp_path / "a.png")
    assert_one_line_error(invoke_view(str(tmp_path / "set"), "--input", str(photo)), "--input is for a single")


def test_a_missing_input_photo(tmp_path, fake_bundle):
    stem = synthetic_capture(tmp_path)
    assert_one_line_error(invoke_view(str(stem), "--input", str(tmp_path / "gone.jpg")),
                          str(tmp_path / "gone.jpg"), "no such file")


def test_without_the_bundle_view_says_how_to_get_it(tmp_path, monkeypatch):
    assets = tmp_path / "assets"  # the page's own files, without a bundle beside them
    assets.mkdir()
    for name in ("page.html", "viewer.js", "viewer.css"):
        shutil.copy(view_module._ASSETS / name, assets / name)
    monkeypatch.setattr(view_module, "_ASSETS", assets)
    monkeypatch.setattr(view_module, "_CHECKOUT_BUNDLE", tmp_path / "missing" / "three.iife.js")
    stem = synthetic_capture(tmp_path / "cap")
    assert_one_line_error(invoke_view(str(stem)), "three.js bundle", "make install")
    assert not list((tmp_path / "cap").glob("*.html"))


# --- serving, opening, no torch -------------------------------------------------------------------


@needs_bundle
def test_serve_prints_a_local_url_that_serves_the_page_and_stops_on_ctrl_c(tmp_path):
    stem = synthetic_capture(tmp_path)
    proc = subprocess.Popen([sys.executable, "-m", "surfacenet_cli", "view", str(stem), "--serve"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = proc.stdout.readline().strip()
        assert re.fullmatch(r"http://127\.0\.0\.1:\d+/tile\.view\.html", url), url
        with urllib.request.urlopen(url, timeout=30) as response:
            assert response.read() == (tmp_path / "tile.view.html").read_bytes()
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr
    assert stderr.strip().splitlines()[-1] == "stopped"


def test_open_hands_the_page_to_the_browser(tmp_path, fake_bundle, monkeypatch):
    opened = []
    monkeypatch.setattr("webbrowser.open", lambda url: opened.append(url))
    stem = synthetic_capture(tmp_path)
    assert invoke_view(str(stem), "--open").exit_code == 0
    assert opened == [(tmp_path / "tile.view.html").resolve().as_uri()]


@needs_bundle
def test_view_does_not_import_torch(tmp_path, model):
    photo = random_photo(tmp_path / "p.png")
    capture(model, photo)
    site_dir = tmp_path / "site"
    site_dir.mkdir()
    (site_dir / "sitecustomize.py").write_text(TORCH_BLOCKER)
    report = tmp_path / "report.json"
    proc = subprocess.run([sys.executable, "-m", "surfacenet_cli", "view", str(tmp_path / "p")],
                          env={**os.environ, "PYTHONPATH": str(site_dir), "NO_TORCH_REPORT": str(report)},
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(report.read_text())
    assert result["loaded"] == [] and result["attempts"] == []


@pytest.mark.skipif(shutil.which("node") is None, reason="node not found (the page's script is checked with node --check)")
def test_the_page_script_parses():
    proc = subprocess.run(["node", "--check", str(ROOT / "surfacenet_cli" / "viewer" / "viewer.js")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
