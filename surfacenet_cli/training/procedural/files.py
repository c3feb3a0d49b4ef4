"""Writing procedural materials to disk: material folders and a contact sheet.

A material folder holds the authors' layout (``diffuse.png normal.png roughness.png specular.png``,
encoded by :func:`surfacenet_cli.io.write_map`), a 16-bit grey ``height.png`` (0 = lowest,
65535 = highest point; the relief is ``height_scale`` texture widths) and ``material.json``
(family, seed, size, height_scale, mixed_with). Every file is written atomically.

The contact sheet has one row per material: a flash rendering (the training renderer, so it needs
torch), then diffuse, normal, roughness, specular and height, each as a file viewer shows it
(sRGB colours, normals as (n+1)/2, grey roughness and height), with the folder name as a label.
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Sequence

import numpy as np
import OpenImageIO as oiio

from ...colorspace import linear_to_srgb
from ...conventions import MAP_NAMES
from ...errors import ImageWriteError
from ...io import write_map
from .material import Material, to_svbrdf_array

__all__ = [
    "MATERIAL_FILES",
    "write_material",
    "write_json",
    "write_png",
    "contact_sheet",
    "SHEET_COLUMNS",
]

#: Files of a material folder, in writing order.
MATERIAL_FILES: tuple[str, ...] = (*(f"{name}.png" for name in MAP_NAMES), "height.png", "material.json")

#: Columns of a contact-sheet row.
SHEET_COLUMNS: tuple[str, ...] = ("render", *MAP_NAMES, "height")


def _atomic(path: str, write) -> None:
    """Call ``write(tmp_path)`` for a hidden temp file beside ``path``, then rename it over ``path``."""
    folder, name = os.path.split(os.path.abspath(path))
    stem, ext = os.path.splitext(name)
    tmp = os.path.join(folder, f".{stem}.{secrets.token_hex(4)}.tmp{ext}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except OSError as exc:
        raise ImageWriteError(f"{path}: cannot write ({exc.strerror or exc})") from None
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_png(path: str | os.PathLike, pixels: np.ndarray) -> None:
    """Write an ``(H, W)`` or ``(H, W, C)`` uint8 or uint16 array as a PNG, atomically.

    Raises:
        ImageWriteError: naming ``path``.
    """
    path = os.fspath(path)
    pixels = np.ascontiguousarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[..., None]
    fmt = {np.dtype(np.uint8): "uint8", np.dtype(np.uint16): "uint16"}.get(pixels.dtype)
    if fmt is None:
        raise ValueError(f"write_png needs uint8 or uint16 pixels, got {pixels.dtype}")
    h, w, c = pixels.shape

    def write(tmp: str) -> None:
        out = oiio.ImageOutput.create("png")
        if out is None or not out.open(tmp, oiio.ImageSpec(w, h, c, fmt)):
            raise OSError(oiio.geterror() or (out.geterror() if out else "no PNG writer"))
        ok = out.write_image(pixels)
        error = out.geterror()
        if not (out.close() and ok):
            raise OSError(error or "PNG write failed")

    _atomic(path, write)


def write_material(folder: str | os.PathLike, material: Material) -> list[str]:
    """Write ``material`` into ``folder`` (created if missing); returns the written paths.

    Raises:
        ImageWriteError: a file or the folder cannot be written (names the path).
    """
    folder = os.fspath(folder)
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as exc:
        raise ImageWriteError(f"{folder}: cannot create the material folder ({exc.strerror or exc})") from None
    written = []
    for name, values in material.maps().items():
        path = os.path.join(folder, f"{name}.png")
        write_map(path, name, values, fmt="png")
        written.append(path)
    path = os.path.join(folder, "height.png")
    write_png(path, np.round(np.clip(material.height[..., 0], 0, 1) * 65535).astype(np.uint16))
    written.append(path)
    info = {
        "generator": "surfacenet procedural",
        "family": material.family,
        "mixed_with": material.mixed_with,
        "seed": material.seed,
        "size": material.size,
        "height_scale": material.height_scale,
        "height_encoding": "16-bit grey, 0 = lowest, 65535 = highest; relief = height_scale texture widths",
    }
    path = os.path.join(folder, "material.json")
    write_json(path, info)
    written.append(path)
    return written


def write_json(path: str | os.PathLike, data: object) -> None:
    """Write ``data`` as indented JSON, atomically; raises ImageWriteError naming ``path``."""

    def write(tmp: str) -> None:
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(data, f, indent=2)
            f.write("\n")

    _atomic(os.fspath(path), write)


def _downsample(x: np.ndarray, side: int) -> np.ndarray:
    """Box-filter an ``(H, W, C)`` square map to ``side`` pixels (integer factors; else nearest)."""
    size = x.shape[0]
    if size <= side:
        return x
    f = size // side
    if size % side == 0:
        return x.reshape(side, f, side, f, x.shape[2]).mean(axis=(1, 3))
    idx = (np.arange(side) * size) // side
    return x[idx][:, idx]


def _flash_renders(materials: Sequence[Material], side: int) -> np.ndarray:
    """``(N, side, side, 3)`` sRGB flash photos of the materials by the training renderer."""
    import torch

    from ...rendering.render import flash_scene, render, to_photo

    maps = []
    for m in materials:
        a = to_svbrdf_array(m)
        if m.size > side:
            a = np.moveaxis(_downsample(np.moveaxis(a, 0, -1), side), -1, 0)
        maps.append(a)
    with torch.no_grad():
        x = torch.from_numpy(np.stack(maps).astype(np.float32))
        photo = to_photo(render(x, flash_scene(len(materials))))
    return photo.permute(0, 2, 3, 1).numpy()


def _label(tile: np.ndarray, text: str) -> np.ndarray:
    """Draw ``text`` in the top-left corner of an ``(h, w, 3)`` float tile (white, dark outline)."""
    buf = oiio.ImageBuf(np.ascontiguousarray(tile, dtype=np.float32))
    size = max(9, tile.shape[0] // 10)
    for dx, dy in ((1, 1), (-1, 1), (1, -1), (-1, -1)):
        oiio.ImageBufAlgo.render_text(buf, 3 + dx, 3 + size + dy, text, size, "", (0.0, 0.0, 0.0))
    oiio.ImageBufAlgo.render_text(buf, 3, 3 + size, text, size, "", (1.0, 1.0, 1.0))
    return buf.get_pixels(oiio.FLOAT).reshape(tile.shape)


def contact_sheet(materials: Sequence[Material], labels: Sequence[str] | None = None, *,
                  tile: int = 128, gap: int = 2) -> np.ndarray:
    """A grid with one row per material and the columns of :data:`SHEET_COLUMNS`.

    Args:
        materials: the materials (any sizes; each map is shown at ``tile`` pixels).
        labels: one text per row, drawn on the render (default: the family names).
        tile: side of one cell in pixels.
        gap: white-ish separation between cells.

    Returns:
        ``(rows * (tile + gap) + gap, 6 * (tile + gap) + gap, 3)`` uint8, sRGB-encoded.
    """
    if not materials:
        raise ValueError("contact_sheet needs at least one material")
    labels = list(labels) if labels is not None else [
        m.family + (f"+{m.mixed_with}" if m.mixed_with else "") for m in materials
    ]
    renders = _flash_renders(materials, tile)
    cols = len(SHEET_COLUMNS)
    sheet = np.full((len(materials) * (tile + gap) + gap, cols * (tile + gap) + gap, 3), 0.85, np.float32)
    for r, m in enumerate(materials):
        cells = [
            renders[r],
            linear_to_srgb(np.clip(m.diffuse, 0, 1)),
            (m.normal + 1) * 0.5,
            np.repeat(m.roughness, 3, axis=2),
            linear_to_srgb(np.clip(m.specular, 0, 1)),
            np.repeat(m.height, 3, axis=2),
        ]
        for c, cell in enumerate(cells):
            img = _downsample(np.asarray(cell, np.float32), tile)
            if img.shape[0] < tile:  # small materials: nearest-neighbour upscale
                idx = (np.arange(tile) * img.shape[0]) // tile
                img = img[idx][:, idx]
            if c == 0:
                img = _label(img, labels[r])
            y, x = gap + r * (tile + gap), gap + c * (tile + gap)
            sheet[y:y + tile, x:x + tile] = img
    return np.round(np.clip(sheet, 0, 1) * 255).astype(np.uint8)
