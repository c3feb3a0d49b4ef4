"""A set of flash photos of one flat material, rectified to its window, with cameras and flashes (numpy).

``capture-set`` builds one either from photos of the printed marker sheet
(:mod:`surfacenet_cli.markers` finds the pose of each) or from photos already rectified to the
window with a ``cameras.json`` beside them (:func:`read_cameras_json`). The fitting core gets it in
patch units (:meth:`PhotoSet.patch_units`).

``cameras.json``
    ::

        {"size_cm": 8.0,
         "photos": [{"file": "00.png", "camera_cm": [x, y, z], "light_cm": [x, y, z]}, ...]}

    ``size_cm``: the side of the square window the photos show (every photo is that window,
    rectified: square, all of one size). Per photo, ``file`` (relative to the JSON's folder),
    ``camera_cm`` (the camera's centre) and optionally ``light_cm`` (the flash; default: at the
    camera). Coordinates in cm, origin at the window's centre, x right, y up, z towards the
    camera; the photo's top row is +y. Every field is checked (:func:`read_cameras_json`); unknown
    fields are refused, so that a misspelt one does not go unnoticed.

Conventions: photos are ``(H, W, 3)`` float32 linear sRGB (``io.read_image``); ``valid`` is
``(H, W)`` bool (seen and not clipped). Numpy-only.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError
from .json_files import read_json

__all__ = [
    "CAMERAS_FILE",
    "CLIP_LEVEL",
    "PaperReference",
    "PhotoSet",
    "CameraEntry",
    "read_cameras_json",
    "clipped_mask",
]

#: The name ``capture-set`` looks for in a folder of rectified photos.
CAMERAS_FILE = "cameras.json"
#: Linear values at or above this (any channel) are clipped: their true value is unknown.
CLIP_LEVEL = 0.98


def clipped_mask(photo: np.ndarray) -> np.ndarray:
    """``(H, W)`` bool: where any channel of the linear ``(H, W, 3)`` photo is at or above :data:`CLIP_LEVEL`."""
    return np.asarray(photo).max(axis=-1) >= CLIP_LEVEL


@dataclass(frozen=True)
class PaperReference:
    """White paper seen around the window (the marker sheet): the exposure reference.

    Attributes:
        points_cm: ``(M, 2)`` float32 ``(x, y)`` of the samples, cm, window-centred.
        values: ``(K, M, 3)`` float32 linear photo values there.
        valid: ``(K, M)`` bool: seen, not clipped, not on a marker.
        albedo: the paper's diffuse albedo assumed (linear).
    """

    points_cm: np.ndarray
    values: np.ndarray
    valid: np.ndarray
    albedo: float


@dataclass(frozen=True)
class PhotoSet:
    """Rectified photos of one material.

    Attributes:
        names: the photos' file names (as given), for messages and ``fit.json``.
        photos: ``(H, W, 3)`` float32 linear each, all one size, square.
        valid: ``(H, W)`` bool each.
        cameras_cm, lights_cm: ``(K, 3)`` float64, cm, window-centred (see the module docstring).
        size_cm: the window's side.
        paper: the white-paper reference, or ``None``.
        poses: per photo, extra geometry for ``fit.json`` (the marker path's rotation and
            reprojection error), else empty dicts.
    """

    names: tuple[str, ...]
    photos: tuple[np.ndarray, ...]
    valid: tuple[np.ndarray, ...]
    cameras_cm: np.ndarray
    lights_cm: np.ndarray
    size_cm: float
    paper: PaperReference | None = None
    poses: tuple[dict[str, Any], ...] = field(default_factory=tuple)

    @property
    def count(self) -> int:
        return len(self.photos)

    @property
    def size(self) -> tuple[int, int]:
        return self.valid[0].shape[:2]

    def patch_scale(self) -> float:
        """Patch units per cm: the window spans ``[-1, 1]``, so ``2 / size_cm``."""
        return 2.0 / self.size_cm

    def frontal_index(self) -> int:
        """The photo whose camera looks most straight down on the window's centre."""
        c = np.asarray(self.cameras_cm, dtype=np.float64)
        cos = c[:, 2] / np.linalg.norm(c, axis=1)
        return int(np.argmax(cos))


@dataclass(frozen=True)
class CameraEntry:
    """One photo of ``cameras.json``."""

    file: Path
    camera_cm: tuple[float, float, float]
    light_cm: tuple[float, float, float]


def _vector(value: Any, where: str, json_path: Path) -> tuple[float, float, float]:
    if (not isinstance(value, Sequence) or isinstance(value, str) or len(value) != 3
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        raise InputError(f"{json_path}: {where} must be a list of 3 numbers [x, y, z] in cm, got {json.dumps(value)}")
    out = tuple(float(v) for v in value)
    if not all(math.isfinite(v) for v in out):
        raise InputError(f"{json_path}: {where} must be finite, got {json.dumps(value)}")
    if out[2] <= 0:
        raise InputError(f"{json_path}: {where} has z = {out[2]:g}; z is the height above the material (towards the "
                         "camera) and must be positive")
    return out  # type: ignore[return-value]


_TOP_KEYS = {"size_cm", "photos"}
_PHOTO_KEYS = {"file", "camera_cm", "light_cm"}


def read_cameras_json(path: str | Path) -> tuple[float, list[CameraEntry]]:
    """Read and check ``cameras.json``: ``(size_cm, entries)``.

    Raises:
        InputError: unreadable file or any bad field; the message names the file, the field
            (``photos[2].camera_cm``) and why.
    """
    path = Path(path)
    doc = read_json(path, "cameras.json")
    if not isinstance(doc, dict):
        raise InputError(f"{path}: must be a JSON object with size_cm and photos")
    unknown = sorted(set(doc) - _TOP_KEYS)
    if unknown:
        raise InputError(f"{path}: unknown field {unknown[0]!r} (fields: size_cm, photos)")
    size = doc.get("size_cm")
    if size is None:
        raise InputError(f"{path}: size_cm is missing (the side of the square window the photos show, in cm)")
    if not isinstance(size, (int, float)) or isinstance(size, bool) or not math.isfinite(size) or size <= 0:
        raise InputError(f"{path}: size_cm must be a positive number of cm, got {json.dumps(size)}")
    photos = doc.get("photos")
    if photos is None:
        raise InputError(f"{path}: photos is missing (a list of {{file, camera_cm, light_cm}})")
    if not isinstance(photos, list) or not photos:
        raise InputError(f"{path}: photos must be a non-empty list, got {json.dumps(photos)[:60]}")
    entries: list[CameraEntry] = []
    seen: set[Path] = set()
    for i, item in enumerate(photos):
        where = f"photos[{i}]"
        if not isinstance(item, dict):
            raise InputError(f"{path}: {where} must be an object with file and camera_cm")
        unknown = sorted(set(item) - _PHOTO_KEYS)
        if unknown:
            raise InputError(f"{path}: {where} has unknown field {unknown[0]!r} (fields: file, camera_cm, light_cm)")
        name = item.get("file")
        if not isinstance(name, str) or not name.strip():
            raise InputError(f"{path}: {where}.file must be a file name, got {json.dumps(name)}")
        file = (path.parent / name)
        if not file.is_file():
            raise InputError(f"{path}: {where}.file {name!r}: no such file in {path.parent}")
        if file.resolve() in seen:
            raise InputError(f"{path}: {where}.file {name!r} is listed twice")
        seen.add(file.resolve())
        if "camera_cm" not in item:
            raise InputError(f"{path}: {where}.camera_cm is missing (the camera's centre [x, y, z] in cm)")
        camera = _vector(item["camera_cm"], f"{where}.camera_cm", path)
        light = _vector(item["light_cm"], f"{where}.light_cm", path) if "light_cm" in item else camera
        entries.append(CameraEntry(file, camera, light))
    return float(size), entries
