"""Blender loads a surfacenet ``.gltf``: the material's textures are connected, and it renders.

Runs inside Blender's Python, either the ``bpy`` module (``pip install bpy``, Python 3.11, kept
in its own virtual environment because it pins numpy < 2) or the Blender program::

    .venv-blender/bin/python scripts/blender_check.py OUT/photo.gltf --render OUT/photo_preview.png
    blender --background --factory-startup --python scripts/blender_check.py -- OUT/photo.gltf --render ...

It imports the file into an empty scene with Blender's own glTF importer and checks the imported
material's Principled BSDF:

* ``Base Color`` is linked from an image texture of ``*_basecolor.png`` read as sRGB;
* ``Roughness`` and ``Metallic`` are linked (through a Separate Color node) from an image texture
  of ``*_orm.png`` read as Non-Color, from its green and blue channels;
* ``Normal`` is linked from a Normal Map node in tangent space whose colour is an image texture
  of ``*_normal.png`` read as Non-Color;

then renders the quad head-on (orthographic camera, a light beside it, Cycles on the CPU) to a
small PNG and checks the frame is not blank. Prints one JSON report on stdout; exit status 0 when
every check passed, 1 otherwise. Uses nothing but ``bpy`` and the standard library.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import bpy


def _arguments(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("gltf", type=Path, help="the .gltf written by surfacenet capture --material gltf")
    parser.add_argument("--render", type=Path, help="write a preview frame to this PNG")
    parser.add_argument("--size", type=int, default=128, help="preview side in pixels (default 128)")
    parser.add_argument("--samples", type=int, default=8, help="Cycles samples per pixel (default 8)")
    parser.add_argument("--light", choices=tuple(LIGHTS), default="front",
                        help="where the point light is: front (beside the camera, default), or grazing the "
                             "quad from the top, bottom, left or right of the frame")
    # Inside the Blender program, the script's own arguments follow "--".
    return parser.parse_args(argv[argv.index("--") + 1:] if "--" in argv else argv[1:])


#: Point light positions (Blender coordinates; the quad spans x, z in [-0.5, 0.5] at y = 0, facing -Y)
#: and powers: near the camera like a flash, or low over one edge of the frame, where the light
#: grazes the surface and a tilt of its normals towards the light shows.
LIGHTS: dict[str, tuple[tuple[float, float, float], float]] = {
    "front": ((0.4, -1.5, 0.4), 60.0),
    "top": ((0.0, -0.25, 1.5), 100.0),
    "bottom": ((0.0, -0.25, -1.5), 100.0),
    "left": ((-1.5, -0.25, 0.0), 100.0),
    "right": ((1.5, -0.25, 0.0), 100.0),
}


def _source(socket: bpy.types.NodeSocket) -> tuple[bpy.types.Node, str] | None:
    """The node (and its output's name) linked into ``socket``, if any."""
    if not socket.is_linked:
        return None
    link = socket.links[0]
    return link.from_node, link.from_socket.name


def _image_node(found: tuple[bpy.types.Node, str] | None) -> bpy.types.Node | None:
    return found[0] if found is not None and found[0].type == "TEX_IMAGE" else None


def _describe_image(node: bpy.types.Node | None) -> dict:
    if node is None or node.image is None:
        return {"file": None, "colorspace": None}
    return {"file": Path(bpy.path.abspath(node.image.filepath)).name,
            "colorspace": node.image.colorspace_settings.name,
            "size": list(node.image.size)}


def check_material(material: bpy.types.Material) -> tuple[dict, list[str]]:
    """What feeds the material's Principled BSDF, and the list of failed checks."""
    failures: list[str] = []
    nodes = material.node_tree.nodes if material.node_tree is not None else []
    bsdf = next((n for n in nodes if n.type == "BSDF_PRINCIPLED"), None)
    if bsdf is None:
        return {}, [f"material {material.name!r} has no Principled BSDF"]

    base = _image_node(_source(bsdf.inputs["Base Color"]))
    report = {"base_color": _describe_image(base)}
    if base is None or not report["base_color"]["file"] or not report["base_color"]["file"].endswith("_basecolor.png"):
        failures.append("Base Color is not linked from the *_basecolor.png texture")
    elif report["base_color"]["colorspace"] != "sRGB":
        failures.append(f"the base colour texture is read as {report['base_color']['colorspace']}, not sRGB")

    for port, channel in (("Roughness", "Green"), ("Metallic", "Blue")):
        found = _source(bsdf.inputs[port])
        separate = found[0] if found is not None and found[0].type == "SEPARATE_COLOR" else None
        image = _image_node(_source(separate.inputs["Color"])) if separate is not None else None
        described = _describe_image(image)
        described["channel"] = found[1] if found is not None else None
        report[port.lower()] = described
        if image is None or not (described["file"] or "").endswith("_orm.png"):
            failures.append(f"{port} is not linked from the *_orm.png texture")
        elif described["channel"] != channel:
            failures.append(f"{port} reads the ORM texture's {described['channel']} channel, not {channel}")
        elif described["colorspace"] != "Non-Color":
            failures.append(f"the ORM texture is read as {described['colorspace']}, not Non-Color")

    found = _source(bsdf.inputs["Normal"])
    normal_map = found[0] if found is not None and found[0].type == "NORMAL_MAP" else None
    image = _image_node(_source(normal_map.inputs["Color"])) if normal_map is not None else None
    report["normal"] = _describe_image(image)
    report["normal"]["space"] = normal_map.space if normal_map is not None else None
    if image is None or not (report["normal"]["file"] or "").endswith("_normal.png"):
        failures.append("Normal is not linked from a Normal Map node fed by the *_normal.png texture")
    elif normal_map.space != "TANGENT":
        failures.append(f"the normal map is in {normal_map.space} space, not TANGENT")
    elif report["normal"]["colorspace"] != "Non-Color":
        failures.append(f"the normal texture is read as {report['normal']['colorspace']}, not Non-Color")
    return report, failures


def render_preview(target: Path, size: int, samples: int, light_at: str = "front") -> dict:
    """Render the imported quad head-on to ``target`` (PNG) and describe the frame."""
    scene = bpy.context.scene
    # glTF is +Y up and the quad faces glTF +Z; Blender's importer turns that into Blender -Y,
    # so the camera looks along +Y at the quad, which spans x and z in [-0.5, 0.5].
    camera = bpy.data.objects.new("preview_camera", bpy.data.cameras.new("preview_camera"))
    camera.data.type = "ORTHO"
    camera.data.ortho_scale = 1.0
    camera.location = (0.0, -2.0, 0.0)
    camera.rotation_euler = (math.pi / 2, 0.0, 0.0)
    scene.collection.objects.link(camera)
    scene.camera = camera
    light = bpy.data.objects.new("preview_light", bpy.data.lights.new("preview_light", "POINT"))
    light.location, light.data.energy = LIGHTS[light_at]
    scene.collection.objects.link(light)

    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = False
    scene.render.resolution_x = scene.render.resolution_y = size
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.render.filepath = str(target.resolve())
    bpy.ops.render.render(write_still=True)

    image = bpy.data.images.load(str(target.resolve()))
    pixels = list(image.pixels)  # RGBA floats of the written 8-bit file, bottom row first
    rgb = [pixels[k:k + 3] for k in range(0, len(pixels), 4)]
    luma = [0.2126 * r + 0.7152 * g + 0.0722 * b for r, g, b in rgb]
    mean = sum(luma) / len(luma)
    spread = math.sqrt(sum((v - mean) ** 2 for v in luma) / len(luma))
    return {"file": str(target), "size": list(image.size), "mean": round(mean, 4), "std": round(spread, 4)}


def main(argv: list[str]) -> int:
    args = _arguments(argv)
    gltf = args.gltf.resolve()
    if not gltf.is_file():
        print(json.dumps({"ok": False, "failures": [f"{args.gltf}: no such file"]}))
        return 1
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(gltf))
    report: dict = {"blender": bpy.app.version_string, "gltf": str(args.gltf)}
    failures: list[str] = []
    materials = [m for m in bpy.data.materials if m.users > 0]
    report["materials"] = [m.name for m in materials]
    if len(materials) != 1:
        failures.append(f"expected one material, found {len(materials)}")
    else:
        report["links"], found = check_material(materials[0])
        failures.extend(found)
    meshes = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    report["meshes"] = [{"name": o.name, "vertices": len(o.data.vertices), "uv_layers": len(o.data.uv_layers)}
                        for o in meshes]
    if len(meshes) != 1 or len(meshes[0].data.vertices) != 4 or len(meshes[0].data.uv_layers) != 1:
        failures.append("expected one quad mesh with one UV layer")
    if args.render is not None and not failures:
        report["render"] = render_preview(args.render, args.size, args.samples, args.light)
        # Lit from the front, a frame of one flat value would mean the quad was missed or rendered
        # black. (A grazing light may rightly leave a quad tilted away from it dark.)
        if args.light == "front" and (report["render"]["mean"] < 0.02 or report["render"]["std"] < 0.005):
            failures.append(f"the preview frame looks blank (mean {report['render']['mean']}, "
                            f"std {report['render']['std']})")
    report["ok"] = not failures
    report["failures"] = failures
    print(json.dumps(report, indent=2))
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv))
