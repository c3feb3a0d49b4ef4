"""Material files that reference a capture's maps: glTF 2.0 (``.gltf``) and MaterialX (``.mtlx``).

``surfacenet capture --material gltf,mtlx`` writes ``{stem}.gltf`` and/or ``{stem}.mtlx`` beside
the maps. Each file references the maps by path relative to its own folder, so the folder can be
moved or zipped as a whole.

glTF 2.0 (:func:`gltf_document`)
    One node, one mesh: a unit quad in the XY plane (``-0.5 .. 0.5``), facing +Z (towards a
    viewer's default camera), with POSITION, NORMAL (+Z), TANGENT (+X, w = +1) and TEXCOORD_0;
    glTF's UV origin is the image's top-left corner, so the top-left vertex has UV (0, 0) and
    the image appears upright. The vertex and index data (204 bytes) are embedded in the file as
    a base64 ``data:`` URI: a quad does not justify a side ``.bin`` that could be separated from
    its ``.gltf`` or collide with another file. One metallic-roughness material:

    ======================================  =========================================
    glTF slot                               map file
    ======================================  =========================================
    pbrMetallicRoughness.baseColorTexture   ``{stem}_basecolor.png`` (sRGB)
    pbrMetallicRoughness.metallicRoughness  ``{stem}_orm.png`` (glTF reads G rough, B metal)
    occlusionTexture                        ``{stem}_orm.png`` (glTF reads R)
    normalTexture                           ``{stem}_normal.png`` (OpenGL, +Y up, as glTF wants)
    ======================================  =========================================

    glTF core textures are PNG or JPEG only; :func:`gltf_document` refuses any other file.

MaterialX (:func:`mtlx_document`)
    A ``standard_surface`` shader in a ``surfacematerial``, fed by a node graph of ``image``
    nodes: base colour (``color3``, colour space ``srgb_texture``), metalness and roughness
    (``float``, ``raw``), and the normal map (``vector3``, ``raw``) through a ``normalmap`` node
    (tangent space, OpenGL +Y up, decoded from ``(n + 1) / 2``). The single-channel
    ``{stem}_metallic`` and ``{stem}_roughness`` maps are referenced rather than channels of the
    ORM map: a float ``image`` node reads the first channel, which needs no extract nodes. Written
    with the standard library's XML writer; the tests validate it with MaterialX itself.

Both writers expect the integer encodings of :mod:`surfacenet_cli.conventions` (PNG or TIFF
files: sRGB base colour, ``(n + 1) / 2`` normals, linear data), hence ``surfacenet capture``
always points them at PNG maps (see its ``--material`` option).

Files are written atomically (:func:`surfacenet_cli.io.atomic_write`). numpy/stdlib only.
"""

from __future__ import annotations

import base64
import json
import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

import numpy as np

from . import __version__
from .errors import ImageWriteError
from .io import atomic_write

__all__ = [
    "MaterialFormat",
    "MATERIAL_FORMATS",
    "MATERIAL_NAMES",
    "GLTF_TEXTURE_EXTENSIONS",
    "GLTF_MAPS",
    "MTLX_MAPS",
    "get_material_format",
    "parse_materials",
    "material_maps",
    "material_filename",
    "quad_mesh",
    "gltf_document",
    "mtlx_document",
    "write_gltf",
    "write_mtlx",
    "write_material",
]

#: File extensions (lower case) of the images glTF 2.0 core accepts, with their MIME types.
GLTF_TEXTURE_EXTENSIONS: dict[str, str] = {"png": "image/png", "jpg": "image/jpeg", "jpeg": "image/jpeg"}

#: Maps each material file references.
GLTF_MAPS: tuple[str, ...] = ("basecolor", "orm", "normal")
MTLX_MAPS: tuple[str, ...] = ("basecolor", "metallic", "roughness", "normal")

# glTF enums (the specification's WebGL constants).
_FLOAT, _UNSIGNED_SHORT = 5126, 5123
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_LINEAR, _LINEAR_MIPMAP_LINEAR, _REPEAT = 9729, 9987, 10497


# --- the quad ---------------------------------------------------------------------------------------


def quad_mesh() -> dict[str, np.ndarray]:
    """The unit quad of the glTF file, as the arrays stored in its buffer.

    Returns:
        ``positions`` (4, 3) float32 in ``[-0.5, 0.5]`` on z = 0, counter-clockwise from the
        bottom-left corner seen from +Z; ``normals`` (4, 3) all +Z; ``tangents`` (4, 4) all
        (1, 0, 0, 1): +X is the direction of increasing u and w = +1 makes the bitangent
        ``cross(N, T) * w`` = +Y, the image's up, which is what an OpenGL (+Y up) normal map needs;
        ``texcoords`` (4, 2) float32 with glTF's top-left UV origin (so v = 1 at the bottom edge);
        ``indices`` (6,) uint16, two counter-clockwise triangles (front face +Z).
    """
    positions = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]], np.float32)
    texcoords = np.stack([positions[:, 0] + 0.5, 0.5 - positions[:, 1]], axis=1).astype(np.float32)
    return {
        "positions": positions,
        "normals": np.tile(np.array([0.0, 0.0, 1.0], np.float32), (4, 1)),
        "tangents": np.tile(np.array([1.0, 0.0, 0.0, 1.0], np.float32), (4, 1)),
        "texcoords": texcoords,
        "indices": np.array([0, 1, 2, 0, 2, 3], np.uint16),
    }


# --- glTF -------------------------------------------------------------------------------------------


def _image_uri(path: str) -> str:
    # A relative URI reference (RFC 3986): spaces and other reserved characters percent-encoded,
    # "/" kept as the separator.
    return quote(Path(path).as_posix(), safe="/")


def _mime_type(path: str) -> str:
    ext = os.path.splitext(path)[1].lstrip(".").lower()
    try:
        return GLTF_TEXTURE_EXTENSIONS[ext]
    except KeyError:
        raise ValueError(
            f"{path}: glTF 2.0 textures must be PNG or JPEG, not {('.' + ext) if ext else 'a file without extension'}"
        ) from None


def _require(textures: Mapping[str, str], names: tuple[str, ...], what: str) -> None:
    missing = [n for n in names if n not in textures]
    if missing:
        raise ValueError(f"{what} needs the maps {', '.join(names)}; missing: {', '.join(missing)}")


def gltf_document(name: str, textures: Mapping[str, str]) -> dict:
    """The glTF 2.0 JSON of a textured unit quad (see the module docstring).

    Args:
        name: material, mesh and node name (the photo's stem).
        textures: ``{"basecolor", "orm", "normal": path}``, each a PNG or JPEG path relative to
            the ``.gltf`` file's folder; other keys are ignored.

    Returns:
        The document as a JSON-serialisable dict.

    Raises:
        ValueError: a map is missing or is not a PNG/JPEG file.
    """
    _require(textures, GLTF_MAPS, "a glTF material")
    mesh = quad_mesh()
    blobs = [mesh["positions"], mesh["normals"], mesh["tangents"], mesh["texcoords"], mesh["indices"]]
    views, offset = [], 0
    for blob in blobs:
        # Every view starts on a 4-byte boundary (vertex attributes must); the index view is last,
        # so no padding is ever needed with these sizes.
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": blob.nbytes})
        offset += blob.nbytes
    for view in views[:4]:
        view["target"] = _ARRAY_BUFFER
    views[4]["target"] = _ELEMENT_ARRAY_BUFFER
    data = b"".join(np.ascontiguousarray(b).astype(b.dtype.newbyteorder("<"), copy=False).tobytes() for b in blobs)
    accessors = [
        {"bufferView": 0, "componentType": _FLOAT, "count": 4, "type": "VEC3",
         "min": mesh["positions"].min(axis=0).tolist(), "max": mesh["positions"].max(axis=0).tolist()},
        {"bufferView": 1, "componentType": _FLOAT, "count": 4, "type": "VEC3"},
        {"bufferView": 2, "componentType": _FLOAT, "count": 4, "type": "VEC4"},
        {"bufferView": 3, "componentType": _FLOAT, "count": 4, "type": "VEC2"},
        {"bufferView": 4, "componentType": _UNSIGNED_SHORT, "count": 6, "type": "SCALAR"},
    ]
    images = [{"name": f"{name}_{m}", "uri": _image_uri(textures[m]), "mimeType": _mime_type(textures[m])}
              for m in GLTF_MAPS]
    index = {m: k for k, m in enumerate(GLTF_MAPS)}
    return {
        "asset": {"version": "2.0", "generator": f"surfacenet {__version__}"},
        "scene": 0,
        "scenes": [{"name": name, "nodes": [0]}],
        "nodes": [{"name": name, "mesh": 0}],
        "meshes": [{"name": name, "primitives": [{
            "attributes": {"POSITION": 0, "NORMAL": 1, "TANGENT": 2, "TEXCOORD_0": 3},
            "indices": 4, "material": 0, "mode": 4}]}],
        "materials": [{
            "name": name,
            "pbrMetallicRoughness": {
                "baseColorTexture": {"index": index["basecolor"]},
                # The factors multiply the texture values; 1 leaves the maps as they are.
                "metallicFactor": 1.0,
                "roughnessFactor": 1.0,
                "metallicRoughnessTexture": {"index": index["orm"]},
            },
            "occlusionTexture": {"index": index["orm"], "strength": 1.0},
            "normalTexture": {"index": index["normal"], "scale": 1.0},
        }],
        "textures": [{"sampler": 0, "source": k} for k in range(len(images))],
        "images": images,
        # Repeat wrapping: the maps of a --seamless capture tile when the UVs are scaled.
        "samplers": [{"magFilter": _LINEAR, "minFilter": _LINEAR_MIPMAP_LINEAR, "wrapS": _REPEAT, "wrapT": _REPEAT}],
        "buffers": [{"byteLength": len(data),
                     "uri": "data:application/octet-stream;base64," + base64.b64encode(data).decode("ascii")}],
        "bufferViews": views,
        "accessors": accessors,
    }


# --- MaterialX --------------------------------------------------------------------------------------


def _mtlx_name(text: str) -> str:
    # MaterialX element names: letters, digits and underscores, not starting with a digit.
    cleaned = re.sub(r"[^A-Za-z0-9_]", "_", text)
    return cleaned if cleaned[:1].isalpha() or cleaned[:1] == "_" else f"_{cleaned}"


def mtlx_document(name: str, textures: Mapping[str, str]) -> str:
    """The MaterialX 1.39 document (XML text) of a ``standard_surface`` material (module docstring).

    Args:
        name: the photo's stem; element names are derived from it (invalid characters become ``_``).
        textures: ``{"basecolor", "metallic", "roughness", "normal": path}`` relative to the
            ``.mtlx`` file's folder, integer-encoded files (PNG, TIFF); other keys are ignored.

    Raises:
        ValueError: a map is missing.
    """
    _require(textures, MTLX_MAPS, "a MaterialX material")
    base = _mtlx_name(name)
    # The document's working colour space: what srgb_texture images are converted to.
    root = ET.Element("materialx", version="1.39", colorspace="lin_rec709")
    graph = ET.SubElement(root, "nodegraph", name=f"NG_{base}")
    # (map, image node type, colour space, standard_surface input)
    layers = (
        ("basecolor", "color3", "srgb_texture", "base_color"),
        ("metallic", "float", "raw", "metalness"),
        ("roughness", "float", "raw", "specular_roughness"),
    )
    for map_name, kind, space, _ in layers:
        node = ET.SubElement(graph, "image", name=f"{map_name}_image", type=kind)
        ET.SubElement(node, "input", name="file", type="filename", value=Path(textures[map_name]).as_posix(),
                      colorspace=space)
        ET.SubElement(graph, "output", name=f"{map_name}_output", type=kind, nodename=f"{map_name}_image")
    normal_image = ET.SubElement(graph, "image", name="normal_image", type="vector3")
    ET.SubElement(normal_image, "input", name="file", type="filename", value=Path(textures["normal"]).as_posix(),
                  colorspace="raw")
    normalmap = ET.SubElement(graph, "normalmap", name="normalmap", type="vector3")
    ET.SubElement(normalmap, "input", name="in", type="vector3", nodename="normal_image")
    ET.SubElement(graph, "output", name="normal_output", type="vector3", nodename="normalmap")

    shader = ET.SubElement(root, "standard_surface", name=f"SR_{base}", type="surfaceshader")
    # base weight 1: the base colour map is the albedo itself, not scaled down (the default is 0.8).
    ET.SubElement(shader, "input", name="base", type="float", value="1")
    for map_name, kind, _, port in layers:
        ET.SubElement(shader, "input", name=port, type=kind, nodegraph=f"NG_{base}", output=f"{map_name}_output")
    ET.SubElement(shader, "input", name="normal", type="vector3", nodegraph=f"NG_{base}", output="normal_output")
    material = ET.SubElement(root, "surfacematerial", name=f"M_{base}", type="material")
    ET.SubElement(material, "input", name="surfaceshader", type="surfaceshader", nodename=f"SR_{base}")
    ET.indent(root, space="  ")
    return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


# --- writers and their registry ---------------------------------------------------------------------


def _write_text(path: str | os.PathLike, text: str) -> None:
    def write(temp: str) -> None:
        with open(temp, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)

    atomic_write(path, write)


def _checked(path: str | os.PathLike, build: Callable[[], str]) -> str:
    try:
        return build()
    except ValueError as exc:
        raise ImageWriteError(f"{os.fspath(path)}: {exc}") from None


def write_gltf(path: str | os.PathLike, name: str, textures: Mapping[str, str]) -> None:
    """Write :func:`gltf_document` to ``path`` atomically.

    Raises:
        ImageWriteError: a map is missing or not PNG/JPEG, or the file cannot be written; names ``path``.
    """
    _write_text(path, _checked(path, lambda: json.dumps(gltf_document(name, textures), indent=2) + "\n"))


def write_mtlx(path: str | os.PathLike, name: str, textures: Mapping[str, str]) -> None:
    """Write :func:`mtlx_document` to ``path`` atomically.

    Raises:
        ImageWriteError: a map is missing or the file cannot be written; names ``path``.
    """
    _write_text(path, _checked(path, lambda: mtlx_document(name, textures)))


@dataclass(frozen=True)
class MaterialFormat:
    """One kind of material file.

    Attributes:
        name: the registry key (``--material`` value).
        extension: file extension, without the dot (``{stem}.{extension}``).
        maps: the maps the file references (``{stem}_{map}.png`` beside it).
        write: ``write(path, name, textures)``; ``textures`` maps each of ``maps`` to a path
            relative to ``path``'s folder.
        description: one line for help texts.
    """

    name: str
    extension: str
    maps: tuple[str, ...]
    write: Callable[[str | os.PathLike, str, Mapping[str, str]], None]
    description: str


MATERIAL_FORMATS: dict[str, MaterialFormat] = {
    f.name: f
    for f in (
        MaterialFormat("gltf", "gltf", GLTF_MAPS, write_gltf,
                       "glTF 2.0: a textured unit quad with a metallic-roughness material"),
        MaterialFormat("mtlx", "mtlx", MTLX_MAPS, write_mtlx,
                       "MaterialX 1.39: a standard_surface material with image and normalmap nodes"),
    )
}
MATERIAL_NAMES: tuple[str, ...] = tuple(MATERIAL_FORMATS)


def get_material_format(name: str) -> MaterialFormat:
    """The :data:`MATERIAL_FORMATS` entry ``name``; raises ``ValueError`` listing the valid names."""
    try:
        return MATERIAL_FORMATS[name]
    except KeyError:
        raise ValueError(f"unknown material file {name!r}; valid: {', '.join(MATERIAL_NAMES)}") from None


def parse_materials(text: str) -> tuple[str, ...]:
    """``"mtlx,gltf"`` -> names in registry order, duplicates dropped; ``""`` -> ``()``.

    Raises:
        ValueError: an unknown name (the message lists the valid ones).
    """
    names = [n.strip() for n in text.split(",") if n.strip()]
    for n in names:
        get_material_format(n)
    return tuple(n for n in MATERIAL_NAMES if n in names)


def material_maps(names: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """The maps the material files ``names`` reference, each once, in first-use order."""
    out: list[str] = []
    for n in names:
        out.extend(m for m in get_material_format(n).maps if m not in out)
    return tuple(out)


def material_filename(stem: str, name: str) -> str:
    """File name of material file ``name`` for a photo ``stem``: ``{stem}.{ext}``."""
    return f"{stem}.{get_material_format(name).extension}"


def write_material(name: str, path: str | os.PathLike, material_name: str, textures: Mapping[str, str]) -> None:
    """Write material file ``name`` (a :data:`MATERIAL_FORMATS` key) to ``path``.

    Raises:
        ValueError: unknown ``name`` (lists the valid ones).
        ImageWriteError: see the format's writer.
    """
    get_material_format(name).write(path, material_name, textures)
