"""The page of ``surfacenet view`` in a real browser: headless Chromium renders an example capture.

The example photo is captured with the shipped model exactly as the README says
(``capture ... --workflow metal-rough --material gltf`` then ``view out/NAME``), the page is
opened from disk (``file://``, no server, no network) in headless Chromium driven over the
DevTools pipe (headless_chromium.py), WebGL on SwiftShader. Checked, on screenshots:

* the first frame comes and the canvas is not blank;
* under the uniform white light (radiance 1, no flashlight) the plane's mean colour is the base
  colour map's, within :data:`COLOUR_TOLERANCE` per sRGB channel: Khronos PBR Neutral maps a
  dielectric under uniform white back to its base colour up to the Fresnel term it
  compensates; the map loaded as linear data instead would miss by several times that;
* moving the flashlight moves the highlight: where its foot point goes the pixels brighten,
  where it left they darken;
* the studio light and the photo's render draw too, and the console shows no errors.

Skipped, saying why, without Chromium (``make chromium``) or the three.js bundle (``make install``).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
from headless_chromium import chromium, find_chromium, open_page

from surfacenet_cli import view as view_module

ROOT = Path(__file__).resolve().parents[2]
PHOTO = ROOT / "examples" / "photos" / "painted_planks.png"
#: Largest difference, per sRGB channel in [0, 1], between the plane's mean colour under uniform
#: white light and the base colour map's mean over the same part of the material (8.9 codes).
COLOUR_TOLERANCE = 0.035
#: The flashlight's foot points of the two highlight shots, plane widths.
LIGHT_A, LIGHT_B = (-0.25, 0.2), (0.25, -0.2)
#: Smallest brightening (mean luminance, [0, 1]) where the highlight goes.
HIGHLIGHT_GAIN = 0.1
WIDTH, HEIGHT = 1280, 900

CHROMIUM = find_chromium()
BUNDLE = view_module._CHECKOUT_BUNDLE.is_file() or (view_module._ASSETS / view_module.BUNDLE_NAME).is_file()
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(CHROMIUM is None, reason="Chromium not found: make chromium (apt-get install chromium), "
                       "or set SURFACENET_CHROMIUM"),
    pytest.mark.skipif(not BUNDLE, reason="the viewer's three.js bundle is not built: make install "
                       "(npm ci and npm run build in tools/viewer)"),
]


def _cli(*args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "SURFACENET_MODEL"}
    proc = subprocess.run([sys.executable, "-m", "surfacenet_cli", *args], capture_output=True, text=True,
                          env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return proc


def _pixels(png: bytes, folder: Path, name: str) -> np.ndarray:
    """``(H, W, 3)`` float sRGB values in [0, 1] of a screenshot (also kept as ``folder/name``)."""
    path = folder / name
    path.write_bytes(png)
    return oiio.ImageBuf(str(path)).get_pixels(oiio.FLOAT)[..., :3].astype(np.float64)


def _luma(rgb: np.ndarray) -> np.ndarray:
    return rgb @ np.array([0.2126, 0.7152, 0.0722])


def _window(image: np.ndarray, xy: tuple[float, float], half: int = 15) -> np.ndarray:
    x, y = (int(round(v)) for v in xy)
    return image[y - half:y + half + 1, x - half:x + half + 1]


@pytest.fixture(scope="module")
def page_file(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("view") / "out"
    _cli("capture", str(PHOTO), "-o", str(out), "--workflow", "metal-rough", "--material", "gltf", "--quiet")
    proc = _cli("view", str(out / PHOTO.stem))
    page = out / f"{PHOTO.stem}.view.html"
    assert proc.stderr.strip().splitlines()[-1] == f"wrote {page}"
    return page


@pytest.fixture(scope="module")
def shots(page_file, tmp_path_factory) -> dict:
    """Screenshots and measurements of one browser session over the page."""
    folder = Path(os.environ.get("SURFACENET_VIEW_SHOTS") or tmp_path_factory.mktemp("shots"))
    folder.mkdir(parents=True, exist_ok=True)
    found: dict = {"folder": folder}
    with chromium(CHROMIUM) as browser:
        # Uniform white light and no flashlight from the first frame (the fragment sets the view).
        page = open_page(browser, page_file, fragment="environment=uniform&flashlight=0", width=WIDTH, height=HEIGHT)
        found["ready"] = page.evaluate("surfacenetView.ready", timeout=240)
        found["state"] = page.evaluate("surfacenetView.state()")
        found["textures"] = page.evaluate("surfacenetView.textures()")
        found["canvas"] = page.evaluate("(() => { const r = document.getElementById('view').getBoundingClientRect();"
                                        " return [r.left, r.top, r.right, r.bottom]; })()")
        a = page.evaluate("surfacenetView.aspect")
        found["corners"] = page.evaluate(f"[surfacenetView.project([-0.5, {a / 2}, 0]), "
                                         f"surfacenetView.project([0.5, {-a / 2}, 0])]")
        found["uniform"] = _pixels(page.screenshot(), folder, "uniform.png")
        for name, light in (("light_a", LIGHT_A), ("light_b", LIGHT_B)):
            page.evaluate(f"surfacenetView.set({{environment: 'none', flashlight: true, light: [{light[0]}, {light[1]}]}})")
            found[name] = _pixels(page.screenshot(), folder, f"{name}.png")
            found[f"{name}_foot"] = page.evaluate(f"surfacenetView.project([{light[0]}, {light[1]}, 0])")
        page.evaluate("surfacenetView.set({environment: 'studio', flashlight: true})", timeout=240)
        found["studio"] = _pixels(page.screenshot(), folder, "studio.png")
        # The photo's render: a 2D canvas beside the photo (or its placeholder).
        found["photo_render"] = page.evaluate(
            "(() => { const c = document.querySelector('#photos canvas'); const d = c.getContext('2d')"
            ".getImageData(0, 0, c.width, c.height).data; let s = 0; for (let i = 0; i < d.length; i += 4) "
            "s += d[i] + d[i + 1] + d[i + 2]; return s / (3 * 255 * d.length / 4); })()")
        found["errors"] = page.errors()
        found["console"] = page.console
    return found


def _plane_box(shots: dict, margin: float) -> tuple[int, int, int, int]:
    (x0, y0), (x1, y1) = shots["corners"]
    dx, dy = (x1 - x0) * margin, (y1 - y0) * margin
    return int(round(x0 + dx)), int(round(y0 + dy)), int(round(x1 - dx)), int(round(y1 - dy))


def test_first_frame_and_the_canvas_is_not_blank(shots):
    assert shots["ready"]["frames"] >= 1
    assert shots["state"]["environment"] == "uniform" and shots["state"]["flashlight"] is False
    left, top, right, bottom = (int(round(v)) for v in shots["canvas"])
    canvas = shots["uniform"][top:bottom, left:right]
    assert canvas.shape[0] > 300 and canvas.shape[1] > 300
    x0, y0, x1, y1 = _plane_box(shots, 0.0)
    assert 0 <= left < x0 < x1 < right and 0 <= top < y0 < y1 < bottom  # the plane lies inside the canvas
    plane = shots["uniform"][y0 + 2:y1 - 2, x0 + 2:x1 - 2]
    background = shots["uniform"][top + 5:y0 - 5, left + 5:right - 5]
    assert background.std() < 0.01  # a flat background...
    assert plane.std(axis=(0, 1)).min() > 0.02  # ...and a textured plane, not one colour
    assert np.abs(plane.mean(axis=(0, 1)) - background.mean(axis=(0, 1))).max() > 0.05


def test_the_planes_colour_under_uniform_white_is_the_base_colour_maps(shots, page_file):
    margin = 0.2  # the middle 60 % of the plane, clear of its edges
    x0, y0, x1, y1 = _plane_box(shots, margin)
    rendered = shots["uniform"][y0:y1, x0:x1].mean(axis=(0, 1))
    codes = oiio.ImageBuf(str(page_file.parent / f"{PHOTO.stem}_basecolor.png")).get_pixels(oiio.FLOAT)
    h, w = codes.shape[:2]
    middle = codes[int(h * margin):int(h * (1 - margin)), int(w * margin):int(w * (1 - margin)), :3].astype(np.float64)
    expected = middle.mean(axis=(0, 1))
    assert np.abs(rendered - expected).max() <= COLOUR_TOLERANCE, (rendered, expected)
    # The test can tell: the map's codes taken as linear values (colour handling forgotten) would
    # show as their sRGB encoding, several tolerances off.
    as_linear = np.where(middle <= 0.0031308, 12.92 * middle, 1.055 * middle ** (1 / 2.4) - 0.055).mean(axis=(0, 1))
    assert np.abs(as_linear - expected).max() > 3 * COLOUR_TOLERANCE
    assert shots["textures"] == {"basecolor": "srgb", "orm": "", "normal": ""}  # "" = three's NoColorSpace


def test_moving_the_light_moves_the_highlight(shots):
    a, b = _luma(shots["light_a"]), _luma(shots["light_b"])
    foot_a, foot_b = shots["light_a_foot"], shots["light_b_foot"]
    gain_at_a = _window(a, foot_a).mean() - _window(b, foot_a).mean()
    gain_at_b = _window(b, foot_b).mean() - _window(a, foot_b).mean()
    assert gain_at_a > HIGHLIGHT_GAIN and gain_at_b > HIGHLIGHT_GAIN, (gain_at_a, gain_at_b)
    # The brightest part of each shot (means over 41-px windows on a grid) is nearer its own foot.
    x0, y0, x1, y1 = _plane_box(shots, 0.02)
    for image, own, other in ((a, foot_a, foot_b), (b, foot_b, foot_a)):
        grid = [(x, y) for x in range(x0 + 20, x1 - 20, 10) for y in range(y0 + 20, y1 - 20, 10)]
        brightest = max(grid, key=lambda xy: _window(image, xy, 20).mean())
        assert np.hypot(*np.subtract(brightest, own)) < np.hypot(*np.subtract(brightest, other)), brightest


def test_the_studio_light_and_the_photo_render_draw(shots):
    x0, y0, x1, y1 = _plane_box(shots, 0.1)
    studio, uniform = shots["studio"][y0:y1, x0:x1], shots["uniform"][y0:y1, x0:x1]
    assert np.abs(studio - uniform).mean() > 0.01 and studio.std() > 0.02
    assert shots["photo_render"] > 0.05  # not black


def test_the_console_shows_no_errors(shots):
    assert shots["errors"] == []
    # Warnings other than SwiftShader's "GPU stall due to ReadPixels" performance notes are listed.
    warnings = [m["text"] for m in shots["console"] if m["level"] == "warning"
                and not re.search(r"GPU stall due to ReadPixels", m["text"])]
    assert warnings == []
