"""Blender imports our glTF: textures connected, the image upright, the normal map's frame right.

Runs ``scripts/blender_check.py`` in Blender (see ``blender_tools``) on maps made here whose effect
on a render is known: a base colour with one colour per quadrant must come out in the same
quadrants of the preview; a normal map tilted towards the image's up and right must make the quad
brighter under a light grazing it from the top than from the bottom (and from the right than the
left), while a flat normal map must not. These catch a flipped V or a flipped green channel,
which every validator accepts. (Blender's importer derives its own tangents from the UVs, so the
file's TANGENT attribute is checked by test_material_files, not here.)
"""

from __future__ import annotations

import numpy as np
import OpenImageIO as oiio
import pytest
from blender_tools import require_blender, run_blender_check
from test_material_files import write_png

from surfacenet_cli import material_files as mf

pytestmark = pytest.mark.slow

QUADRANTS = {  # (row half, column half) -> colour of the base colour map (8-bit sRGB)
    (0, 0): (230, 20, 20), (0, 1): (20, 230, 20), (1, 0): (20, 20, 230), (1, 1): (230, 230, 230),
}


def make_material(folder, normal_xyz, *, quadrants: bool = False, stem: str = "probe"):
    side = 32
    base = np.full((side, side, 3), 150, np.uint8)
    if quadrants:
        for (r, c), colour in QUADRANTS.items():
            base[r * side // 2:(r + 1) * side // 2, c * side // 2:(c + 1) * side // 2] = colour
    n = np.asarray(normal_xyz, np.float64)
    n /= np.linalg.norm(n)
    write_png(folder / f"{stem}_basecolor.png", base)
    # Occlusion 1, roughness 0.7, metallic 0: a dull dielectric, so shading follows the normals.
    write_png(folder / f"{stem}_orm.png", np.tile(np.array([255, 178, 0], np.uint8), (side, side, 1)))
    write_png(folder / f"{stem}_normal.png", np.tile(np.rint((n + 1) / 2 * 255).astype(np.uint8), (side, side, 1)))
    target = folder / f"{stem}.gltf"
    mf.write_gltf(target, stem, {m: f"{stem}_{m}.png" for m in mf.GLTF_MAPS})
    return target


def read_preview(path) -> np.ndarray:
    image = oiio.ImageInput.open(str(path))
    assert image is not None, oiio.geterror()
    pixels = image.read_image(0, 0, 0, 3, "float")
    image.close()
    return np.asarray(pixels)


def render(blender, gltf, light: str) -> np.ndarray:
    out = gltf.with_name(f"{gltf.stem}_{light}.png")
    rc, report, stderr = run_blender_check(blender, gltf, "--render", str(out), "--size", "48",
                                           "--samples", "16", "--light", light)
    assert rc == 0 and report["ok"], (report, stderr[-2000:])
    return read_preview(out)


def test_textures_are_connected_and_the_image_is_upright(tmp_path):
    blender = require_blender()
    gltf = make_material(tmp_path, (0, 0, 1), quadrants=True)
    frame = render(blender, gltf, "front")
    h, w, _ = frame.shape
    for (r, c), colour in QUADRANTS.items():
        # The middle of each quadrant of the frame, away from the edges.
        patch = frame[r * h // 2 + h // 8:(r + 1) * h // 2 - h // 8, c * w // 2 + w // 8:(c + 1) * w // 2 - w // 8]
        mean = patch.reshape(-1, 3).mean(axis=0)
        if colour == (230, 230, 230):
            assert mean.min() > 0.6 * mean.max(), (r, c, mean)
        else:
            assert int(np.argmax(mean)) == int(np.argmax(colour)) and mean.max() > 2 * np.sort(mean)[1], (r, c, mean)


def test_normal_map_tilts_the_surface_towards_image_up_and_right(tmp_path):
    blender = require_blender()
    tilted = make_material(tmp_path, (0.45, 0.45, 0.77), stem="tilted")
    flat = make_material(tmp_path, (0, 0, 1), stem="flat")
    lit = {(name, light): float(render(blender, gltf, light).mean())
           for name, gltf in (("tilted", tilted), ("flat", flat)) for light in ("top", "bottom", "left", "right")}
    # Flat: the four lights are placed symmetrically, so the frames agree.
    for a, b in (("top", "bottom"), ("right", "left")):
        assert abs(lit["flat", a] - lit["flat", b]) < 0.1 * lit["flat", a], lit
        assert lit["tilted", a] > 1.3 * lit["tilted", b], lit
