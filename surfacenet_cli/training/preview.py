"""Contact sheets of a material: its maps and relit renders (the library behind ``surfacenet render``).

A sheet is one row of square tiles, each ``size`` pixels::

    [input photo] | diffuse | normal | roughness | specular | flash renders ... | natural renders ...

Maps are shown as they are stored in 8-bit files (diffuse and specular sRGB-encoded, normal
(n + 1) / 2, roughness grey); renders are the radiance clipped to [0, 1] and sRGB-encoded. Flash
renders use the paper's five evaluation positions (camera + flash over the centre and the four
quadrants) or the first ``flash`` of them; natural renders are drawn from ``seed``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from ..colorspace import linear_to_srgb
from ..conventions import MAP_NAMES
from ..errors import DatasetError, ImageWriteError
from ..io import atomic_write
from ..rendering import render as _render
from .evaluation import resize_maps
from .materials import IMAGE_EXTENSIONS, MaterialSample, load_material, load_named_files, stack_maps

__all__ = ["load_maps_for_preview", "map_tiles", "relit_tiles", "contact_sheet", "check_output", "write_png"]


def load_maps_for_preview(paths: Sequence[str | Path], *, normal_convention: str = "opengl") -> MaterialSample:
    """The material named by ``paths``: one material folder or strip, one capture output stem
    (``out/photo`` for ``out/photo_{map}.*``), or several map files (recognised by name).

    Raises:
        DatasetError / ImageReadError: naming what is missing or unreadable.
    """
    paths = [Path(p) for p in paths]
    if not paths:
        raise DatasetError("no maps given")
    if len(paths) == 1:
        path = paths[0]
        if path.is_dir() or path.is_file():
            return load_material(path, normal_convention=normal_convention) if path.is_dir() else load_material(path)
        files = sorted(p for p in path.parent.glob(f"{path.name}_*")
                       if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
        if not files:
            raise DatasetError(f"{path}: no such file or folder, and no {path.name}_{{map}}.* files beside it")
        return load_named_files(files, name=path.name, normal_convention=normal_convention)
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise DatasetError(f"{missing[0]}: no such file")
    return load_named_files(paths, name=paths[0].stem.rsplit("_", 1)[0], normal_convention=normal_convention)


def _square(values: np.ndarray, size: int) -> np.ndarray:
    """Centre-crop ``(H, W, C)`` to a square and resample to ``size`` (antialiased bilinear)."""
    h, w = values.shape[:2]
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    x = torch.from_numpy(np.ascontiguousarray(np.moveaxis(values[top : top + side, left : left + side], -1, 0)))
    if side != size:
        x = torch.nn.functional.interpolate(x[None].float(), size=(size, size), mode="bilinear",
                                            align_corners=False, antialias=side > size)[0]
    return np.ascontiguousarray(np.moveaxis(x.numpy(), 0, -1)).astype(np.float32)


def map_tiles(maps: Mapping[str, np.ndarray]) -> list[np.ndarray]:
    """The four maps as displayable ``(H, W, 3)`` sRGB-encoded tiles in [0, 1], in map order."""
    tiles = []
    for name in MAP_NAMES:
        values = np.asarray(maps[name], dtype=np.float32)
        if name == "normal":
            tile = (values + 1.0) * 0.5
        elif name == "roughness":
            tile = np.repeat(values, 3, axis=-1)
        else:
            tile = linear_to_srgb(np.clip(values, 0.0, 1.0))
        tiles.append(np.clip(tile, 0.0, 1.0).astype(np.float32))
    return tiles


def relit_tiles(maps: Mapping[str, np.ndarray], *, flash: int = 5, natural: int = 2, seed: int = 0) -> list[np.ndarray]:
    """Renders of the material: ``flash`` of the paper's 5 flash positions, then ``natural``
    natural-light scenes drawn from ``seed``; ``(H, W, 3)`` sRGB-encoded tiles in [0, 1]."""
    if not 0 <= flash <= 5:
        raise ValueError(f"flash must be between 0 and 5, got {flash}")
    svbrdf = torch.from_numpy(np.ascontiguousarray(np.moveaxis(stack_maps(maps), -1, 0)))[None]
    scenes = []
    if flash:
        scenes.append(_render.paper_eval_scenes().select(list(range(flash))))
    if natural:
        scenes.append(_render.natural_scene(natural, generator=torch.Generator().manual_seed(seed)))
    if not scenes:
        return []
    scene = _render.concat_scenes(scenes)
    with torch.no_grad():
        radiance = _render.render(svbrdf.expand(scene.batch_size, -1, -1, -1), scene)
        srgb = _render.linear_to_srgb(radiance.clamp(0.0, 1.0))
    return [np.ascontiguousarray(np.moveaxis(t.numpy(), 0, -1)).astype(np.float32) for t in srgb]


def contact_sheet(
    material: MaterialSample,
    *,
    photo: np.ndarray | None = None,
    size: int = 256,
    flash: int = 5,
    natural: int = 2,
    seed: int = 0,
) -> np.ndarray:
    """One row ``[photo] | 4 maps | renders`` of ``size``-pixel tiles.

    Args:
        material: the maps (any size; centre-cropped square and resampled to ``size``).
        photo: optional ``(H, W, 3)`` sRGB-encoded photo in [0, 1] shown first.

    Returns:
        ``(size, size * tiles, 3)`` float32 sRGB-encoded in [0, 1].
    """
    maps = material.maps
    h, w = maps["diffuse"].shape[:2]
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    maps = resize_maps({k: v[top : top + side, left : left + side] for k, v in maps.items()}, (size, size))
    tiles = [] if photo is None else [np.clip(_square(np.asarray(photo, dtype=np.float32), size), 0.0, 1.0)]
    tiles += map_tiles(maps)
    tiles += relit_tiles(maps, flash=flash, natural=natural, seed=seed)
    return np.concatenate(tiles, axis=1)


def check_output(path: str | Path) -> Path:
    """Check that a contact sheet can go to ``path`` (a .png in an existing, writable folder)
    before any work is done; returns the folder.

    Raises:
        ImageWriteError: naming the path and the problem.
    """
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ImageWriteError(f"{path}: the contact sheet is a PNG; use a .png file name")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise ImageWriteError(f"{path}: folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise ImageWriteError(f"{path}: folder {folder} is not writable")
    if path.is_dir():
        raise ImageWriteError(f"{path}: is a folder")
    return folder


def write_png(path: str | Path, srgb: np.ndarray) -> None:
    """Write an sRGB-encoded ``(H, W, 3)`` image in [0, 1] as an 8-bit PNG, atomically (a hidden
    temporary file in the target folder, then a rename).

    Raises:
        ImageWriteError: naming the path.
    """
    import OpenImageIO as oiio

    path = Path(path)
    check_output(path)
    codes = np.round(np.clip(srgb, 0.0, 1.0) * 255.0).astype(np.uint8)
    spec = oiio.ImageSpec(codes.shape[1], codes.shape[0], codes.shape[2], "uint8")
    spec.attribute("oiio:ColorSpace", "sRGB")

    def write(temp: str) -> None:
        out = oiio.ImageOutput.create(temp)
        if out is None or not out.open(temp, spec):
            raise OSError(oiio.geterror() or "cannot open for writing")
        ok = out.write_image(codes)
        error = out.geterror()
        out.close()
        if not ok:
            raise OSError(error or "write failed")

    atomic_write(path, write)
