"""The printed marker sheet: its geometry, drawing it, and finding it in a photo (numpy + OpenCV).

The sheet frames a square window (cut out, laid on the material) with ArUco markers of an OpenCV
dictionary (``cv2.aruco``). In a photo, the markers are detected, the camera's pose is solved from
their corners (``cv2.solvePnP``), the window is rectified to a square, and the white paper between
the window and the markers is sampled: it is the exposure reference (:data:`PAPER_ALBEDO`).

Frames and conventions (stated once, converted at one boundary each)
    * **Sheet frame** (``sheet.json``, mm): origin at the window's centre, x right and y up as the
      printed page is read, z out of the paper towards the camera. A window corner list is
      top-left, top-right, bottom-right, bottom-left; a marker's corners are in ``cv2.aruco``'s
      order (its top-left, top-right, bottom-right, bottom-left as printed).
    * **Camera frame** (OpenCV): x right, y down, z forward; ``X_cam = R X_sheet + t``
      (:class:`SheetPose`). The camera centre in the sheet frame is ``−Rᵀ t`` (z > 0 above the sheet).
    * **Photo pixels** (OpenCV): pixel ``(u, v)`` centres at integers, ``(0, 0)`` the top-left pixel.
    * **Rectified window**: row 0 is the window's top edge (+y), as the maps (:mod:`conventions`).
    * ``--flash-offset X,Y`` (mm) is where the flash sits from the lens as the photo is seen: X to
      the photo's right, Y to its top; in the camera frame that is ``(X, −Y, 0)``.

Intrinsics (:func:`intrinsics`): a pinhole at the photo's centre, square pixels, no distortion;
the focal length from EXIF's 35 mm-equivalent focal length (``f_px = f35 · diagonal_px / 43.27``,
the 35 mm frame's diagonal in mm) or from a field of view across the photo's long side.

Numpy and OpenCV only: no torch.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError, ToolMissingError
from .json_files import read_json

__all__ = [
    "SHEET_FORMAT",
    "DEFAULT_DICTIONARY",
    "PAGES",
    "PAPER_ALBEDO",
    "PAPER_BAND_MM",
    "MIN_MARKERS",
    "MAX_VIEW_ANGLE_DEG",
    "FULL_FRAME_DIAGONAL_MM",
    "Marker",
    "SheetGeometry",
    "default_sheet",
    "sheet_to_json",
    "read_sheet",
    "draw_sheet",
    "write_sheet",
    "Detection",
    "detect_markers",
    "intrinsics",
    "SheetPose",
    "solve_pose",
    "flash_position",
    "rectify_window",
    "paper_points",
    "sample_photo",
    "project_points",
    "require_cv2",
]

SHEET_FORMAT = "surfacenet-marker-sheet"
DEFAULT_DICTIONARY = "DICT_4X4_50"
#: Page sizes (width, height) in mm.
PAGES: dict[str, tuple[float, float]] = {"A4": (210.0, 297.0), "Letter": (215.9, 279.4)}
#: The sheet's white paper, diffuse albedo (linear): office paper reflects 0.8-0.9 of the light;
#: ``--paper-albedo`` overrides it (a measured value, or a grey card's 0.18 on a grey-card sheet).
PAPER_ALBEDO = 0.85
#: The white band outside the window where the paper reference is sampled (mm from its edge):
#: past the cut edge's shadow, short of the markers.
PAPER_BAND_MM = (2.0, 6.0)
#: Fewest markers a pose is solved from (each gives 4 corners).
MIN_MARKERS = 2
#: Steepest accepted view: the angle between the sheet's normal and the direction to the camera.
MAX_VIEW_ANGLE_DEG = 45.0
#: The diagonal of the 35 mm frame (36 × 24 mm), which "35 mm-equivalent" focal lengths refer to.
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)

# The default layout: a 120 mm window, 12 markers of 20 mm in a ring 8 mm outside it.
_WINDOW_MM = 120.0
_MARKER_MM = 20.0
_GAP_MM = 8.0
# Page position of the window's centre (from the page's left and top, mm): centred across, a
# little above the middle so that the instructions fit below.
_WINDOW_TOP_MM = 35.0


def require_cv2():
    """``cv2`` (``opencv-python-headless``), or a one-line error naming the extra that installs it."""
    try:
        import cv2
    except ImportError:
        raise ToolMissingError("marker sheets need OpenCV: pip install 'surfacenet[fit]'") from None
    return cv2


@dataclass(frozen=True)
class Marker:
    """One printed marker: its dictionary id and its corners ``(4, 2)`` mm in the sheet frame."""

    id: int
    corners_mm: np.ndarray


@dataclass(frozen=True)
class SheetGeometry:
    """A marker sheet (see the module docstring for frames).

    Attributes:
        dictionary: the ``cv2.aruco`` dictionary name (``DICT_4X4_50``, ``DICT_APRILTAG_36h11``...).
        window_mm: the window's side.
        markers: the printed markers.
        page: the page's name and ``(width, height)`` mm, and the window centre's position on it
            (from the left and top edges), for drawing; ``None`` for a sheet read without one.
    """

    dictionary: str
    window_mm: float
    markers: tuple[Marker, ...]
    page: tuple[str, tuple[float, float], tuple[float, float]] | None = None

    def window_corners(self) -> np.ndarray:
        """``(4, 2)`` top-left, top-right, bottom-right, bottom-left, mm."""
        s = self.window_mm / 2
        return np.array([[-s, s], [s, s], [s, -s], [-s, -s]], np.float64)

    def marker(self, marker_id: int) -> Marker | None:
        for m in self.markers:
            if m.id == marker_id:
                return m
        return None


def _ring_positions(count_per_side: int, outer: float, marker: float) -> list[tuple[float, float]]:
    """Centres of markers on a square ring of outer side ``outer``: corners and evenly spaced between."""
    half = outer / 2 - marker / 2
    steps = np.linspace(-half, half, count_per_side)
    out: list[tuple[float, float]] = []
    for x in steps:  # top row, left to right
        out.append((x, half))
    for y in steps[::-1][1:]:  # right column, top to bottom
        out.append((half, y))
    for x in steps[::-1][1:]:  # bottom row, right to left
        out.append((x, -half))
    for y in steps[1:-1]:  # left column, bottom to top
        out.append((-half, y))
    return out


def default_sheet(page: str = "A4", dictionary: str = DEFAULT_DICTIONARY) -> SheetGeometry:
    """The sheet ``surfacenet marker-sheet`` prints: a 120 mm window in a ring of 12 markers of 20 mm."""
    if page not in PAGES:
        raise InputError(f"unknown page {page!r}; valid: {', '.join(PAGES)}")
    outer = _WINDOW_MM + 2 * (_GAP_MM + _MARKER_MM)
    markers = []
    h = _MARKER_MM / 2
    for i, (cx, cy) in enumerate(_ring_positions(4, outer, _MARKER_MM)):
        corners = np.array([[cx - h, cy + h], [cx + h, cy + h], [cx + h, cy - h], [cx - h, cy - h]], np.float64)
        markers.append(Marker(i, corners))
    width, height = PAGES[page]
    centre = (width / 2, _WINDOW_TOP_MM + outer / 2)
    return SheetGeometry(dictionary, _WINDOW_MM, tuple(markers), (page, (width, height), centre))


def _round(values: np.ndarray) -> list[list[float]]:
    return [[round(float(x), 4) for x in row] for row in np.asarray(values)]


def sheet_to_json(sheet: SheetGeometry) -> dict[str, Any]:
    """The ``sheet.json`` document of a sheet (mm, sheet frame)."""
    doc: dict[str, Any] = {
        "format": SHEET_FORMAT,
        "version": 1,
        "units": "mm",
        "frame": "origin at the window's centre, x right, y up (as the page is read), z out of the paper",
        "dictionary": sheet.dictionary,
        "window": {"size_mm": sheet.window_mm, "corners_mm": _round(sheet.window_corners())},
        "markers": [{"id": m.id, "corners_mm": _round(m.corners_mm)} for m in sheet.markers],
        "paper": {"albedo_assumed": PAPER_ALBEDO, "reference_band_mm": list(PAPER_BAND_MM)},
    }
    if sheet.page is not None:
        name, size, centre = sheet.page
        doc["page"] = {"name": name, "size_mm": list(size), "window_centre_mm": list(centre)}
    return doc


def _points(value: Any, count: int, where: str, path: Path) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != (count, 2) or not np.all(np.isfinite(arr)):
        raise InputError(f"{path}: {where} must be {count} [x, y] points in mm, got {json.dumps(value)[:80]}")
    return arr


def read_sheet(path: str | Path) -> SheetGeometry:
    """Read a ``sheet.json`` (this tool's, or one written for a sheet printed elsewhere).

    Needed: ``dictionary`` (a ``cv2.aruco`` ``DICT_*`` name), ``window.corners_mm`` (a square, top-left
    first, clockwise as seen), ``markers`` (``id``, ``corners_mm``: 4 points each). Coordinates may
    have any origin: they are moved so that the window's centre is the origin.

    Raises:
        InputError: unreadable, or a field missing or wrong (the message names it).
    """
    path = Path(path)
    doc = read_json(path, "the sheet file")
    if not isinstance(doc, dict):
        raise InputError(f"{path}: a sheet file is a JSON object with dictionary, window and markers")
    cv2 = require_cv2()
    dictionary = doc.get("dictionary")
    if not isinstance(dictionary, str) or not dictionary.startswith("DICT_") or not hasattr(cv2.aruco, dictionary):
        raise InputError(f"{path}: dictionary must be a cv2.aruco dictionary name such as {DEFAULT_DICTIONARY}, "
                         f"got {json.dumps(dictionary)}")
    window = doc.get("window")
    if not isinstance(window, dict) or "corners_mm" not in window:
        raise InputError(f"{path}: window.corners_mm is missing (the window's 4 corners in mm)")
    corners = _points(window["corners_mm"], 4, "window.corners_mm", path)
    sides = np.linalg.norm(np.roll(corners, -1, 0) - corners, axis=1)
    centre = corners.mean(0)
    edge = corners[1] - corners[0]
    if sides.min() <= 0 or sides.max() > 1.01 * sides.min() or abs(edge[1]) > 0.01 * sides[0] or edge[0] <= 0:
        raise InputError(f"{path}: window.corners_mm must be an axis-aligned square, top-left, top-right, "
                         "bottom-right, bottom-left (x right, y up)")
    size = float(sides.mean())
    markers_doc = doc.get("markers")
    if not isinstance(markers_doc, list) or not markers_doc:
        raise InputError(f"{path}: markers must be a non-empty list of {{id, corners_mm}}")
    limit = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)).bytesList.shape[0]
    markers = []
    seen: set[int] = set()
    for i, item in enumerate(markers_doc):
        where = f"markers[{i}]"
        if not isinstance(item, dict):
            raise InputError(f"{path}: {where} must be an object with id and corners_mm")
        marker_id = item.get("id")
        if not isinstance(marker_id, int) or isinstance(marker_id, bool) or not 0 <= marker_id < limit:
            raise InputError(f"{path}: {where}.id must be an integer in [0, {limit}) for {dictionary}, got "
                             f"{json.dumps(marker_id)}")
        if marker_id in seen:
            raise InputError(f"{path}: {where}.id {marker_id} appears twice")
        seen.add(marker_id)
        markers.append(Marker(marker_id, _points(item.get("corners_mm"), 4, f"{where}.corners_mm", path) - centre))
    return SheetGeometry(dictionary, size, tuple(markers), None)


# --------------------------------------------------------------------------------------- drawing


def draw_sheet(sheet: SheetGeometry, dpi: float = 300.0) -> np.ndarray:
    """The printable page, ``(H, W)`` uint8 (255 white), at ``dpi``; the window is drawn as a thin outline
    with "cut out" marks, the markers black on white, a 100 mm scale bar and a line of instructions."""
    cv2 = require_cv2()
    if sheet.page is None:
        raise InputError("this sheet has no page layout to draw (it was read from a sheet.json without one)")
    _, (width_mm, height_mm), (cx_mm, cy_mm) = sheet.page
    per_mm = dpi / 25.4
    page = np.full((round(height_mm * per_mm), round(width_mm * per_mm)), 255, np.uint8)

    def to_px(x: float, y: float) -> tuple[int, int]:
        return round((cx_mm + x) * per_mm), round((cy_mm - y) * per_mm)

    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, sheet.dictionary))
    for m in sheet.markers:
        (x0, y0), (x1, y1) = to_px(*m.corners_mm[0]), to_px(*m.corners_mm[2])
        image = cv2.aruco.generateImageMarker(dictionary, m.id, max(x1 - x0, y1 - y0))
        # Rounding may make the box a pixel off square: every edge stays within half a pixel of the geometry.
        page[y0:y1, x0:x1] = cv2.resize(image, (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST)
    tl, br = to_px(*sheet.window_corners()[0]), to_px(*sheet.window_corners()[2])
    thick = max(1, round(0.3 * per_mm))
    cv2.rectangle(page, tl, br, 0, thick)
    scale = max(1.0, per_mm / 12)
    cv2.putText(page, "cut out this window", (tl[0] + round(4 * per_mm), tl[1] + round(8 * per_mm)),
                cv2.FONT_HERSHEY_SIMPLEX, 0.35 * scale, 0, max(1, round(scale / 2)), cv2.LINE_AA)
    outer_bottom = max(to_px(*c)[1] for m in sheet.markers for c in m.corners_mm)
    y_bar = outer_bottom + round(14 * per_mm)
    x_bar = round((width_mm / 2 - 50) * per_mm)
    cv2.line(page, (x_bar, y_bar), (x_bar + round(100 * per_mm), y_bar), 0, thick * 2)
    for x in (x_bar, x_bar + round(100 * per_mm)):
        cv2.line(page, (x, y_bar - round(2 * per_mm)), (x, y_bar + round(2 * per_mm)), 0, thick * 2)
    lines = ["this bar must measure 100 mm: print at 100 % (no fit-to-page)",
             f"surfacenet marker sheet, {sheet.dictionary}, window {sheet.window_mm:g} mm; keep the paper flat and clean"]
    for i, text in enumerate(lines):
        cv2.putText(page, text, (x_bar - round(20 * per_mm), y_bar + round((8 + 6 * i) * per_mm)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.3 * scale, 0, max(1, round(scale / 2)), cv2.LINE_AA)
    return page


def write_sheet(sheet: SheetGeometry, path: str | Path, *, dpi: float = 300.0) -> Path:
    """Write the page as PDF (``.pdf``) or PNG (``.png``) and ``sheet.json`` beside it; returns the JSON's path.

    Both files are written to temporary names and renamed (an existing sheet is never half-replaced).
    """
    from PIL import Image

    from .io import atomic_write

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".pdf", ".png"):
        raise InputError(f"{path}: the sheet is written as .pdf or .png")
    if not path.parent.is_dir():
        raise InputError(f"{path}: folder {path.parent} does not exist")
    page = Image.fromarray(draw_sheet(sheet, dpi))
    json_path = path.with_name("sheet.json")
    text = json.dumps(sheet_to_json(sheet), indent=1) + "\n"
    atomic_write(path, lambda temp: page.save(temp, format=suffix[1:].upper(), resolution=dpi, dpi=(dpi, dpi)))
    atomic_write(json_path, lambda temp: Path(temp).write_text(text, encoding="utf-8"))
    return json_path


# ------------------------------------------------------------------------------------ detection


@dataclass(frozen=True)
class Detection:
    """A marker found in a photo: its id and corners ``(4, 2)`` in photo pixels (OpenCV)."""

    id: int
    corners_px: np.ndarray


def _grey8(photo_linear: np.ndarray) -> np.ndarray:
    from .colorspace import REC709_LUMA

    luma = np.clip(np.asarray(photo_linear, np.float32) @ np.asarray(REC709_LUMA, np.float32), 0.0, 1.0)
    srgb = np.where(luma <= 0.0031308, 12.92 * luma, 1.055 * np.power(luma, 1 / 2.4) - 0.055)
    return np.round(srgb * 255).astype(np.uint8)


def detect_markers(photo_linear: np.ndarray, sheet: SheetGeometry) -> tuple[list[Detection], list[int]]:
    """Find the sheet's markers in a ``(H, W, 3)`` linear photo: ``(detections of the sheet's ids, other ids seen)``."""
    cv2 = require_cv2()
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, sheet.dictionary))
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(dictionary, params)
    corners, ids, _ = detector.detectMarkers(_grey8(photo_linear))
    found, others = [], []
    if ids is None:
        return found, others
    for c, i in zip(corners, ids.reshape(-1), strict=True):
        if sheet.marker(int(i)) is not None:
            found.append(Detection(int(i), np.asarray(c, np.float64).reshape(4, 2)))
        else:
            others.append(int(i))
    found.sort(key=lambda d: d.id)
    return found, sorted(others)


def intrinsics(width: int, height: int, *, focal_35mm: float | None = None, fov_deg: float | None = None) -> np.ndarray:
    """``(3, 3)`` camera matrix (see the module docstring); exactly one of ``focal_35mm`` and ``fov_deg``."""
    if (focal_35mm is None) == (fov_deg is None):
        raise ValueError("give exactly one of focal_35mm and fov_deg")
    if focal_35mm is not None:
        if not focal_35mm > 0:
            raise InputError(f"the 35 mm-equivalent focal length must be positive, got {focal_35mm}")
        f = focal_35mm * math.hypot(width, height) / FULL_FRAME_DIAGONAL_MM
    else:
        if not 1.0 <= fov_deg < 179.0:
            raise InputError(f"--fov must be between 1 and 179 degrees, got {fov_deg}")
        f = (max(width, height) / 2) / math.tan(math.radians(fov_deg) / 2)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class SheetPose:
    """The camera's pose against the sheet: ``X_cam = R X_sheet + t`` (mm).

    Attributes:
        rotation: ``(3, 3)``. translation: ``(3,)`` mm. camera_mm: ``(3,)`` the camera centre in the
        sheet frame. rms_px: reprojection RMS of the corners used. markers: the ids used.
        view_angle_deg: the angle between the sheet's normal and the direction from the window's
        centre to the camera.
    """

    rotation: np.ndarray
    translation: np.ndarray
    camera_mm: np.ndarray
    rms_px: float
    markers: tuple[int, ...]
    view_angle_deg: float


def solve_pose(detections: Sequence[Detection], sheet: SheetGeometry, camera_matrix: np.ndarray) -> SheetPose:
    """The pose from the detected corners (``cv2.solvePnP``: IPPE for the planar start, then Levenberg-Marquardt).

    Raises:
        ValueError: fewer than :data:`MIN_MARKERS` markers (the caller names the photo).
    """
    cv2 = require_cv2()
    if len(detections) < MIN_MARKERS:
        raise ValueError(f"{len(detections)} markers; at least {MIN_MARKERS} are needed")
    obj = np.concatenate([np.c_[sheet.marker(d.id).corners_mm, np.zeros(4)] for d in detections]).astype(np.float64)
    img = np.concatenate([d.corners_px for d in detections]).astype(np.float64)
    dist = np.zeros(5)
    ok, rvec, tvec = cv2.solvePnP(obj, img, camera_matrix, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise ValueError("the markers' corners give no pose")
    ok, rvec, tvec = cv2.solvePnP(obj, img, camera_matrix, dist, rvec, tvec, useExtrinsicGuess=True,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    rot, _ = cv2.Rodrigues(rvec)
    t = tvec.reshape(3)
    if (rot @ np.zeros(3) + t)[2] <= 0:
        raise ValueError("the sheet is behind the camera")
    proj, _ = cv2.projectPoints(obj, rvec, tvec, camera_matrix, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    camera = -rot.T @ t
    angle = math.degrees(math.acos(max(-1.0, min(1.0, camera[2] / np.linalg.norm(camera)))))
    return SheetPose(rot, t, camera, rms, tuple(d.id for d in detections), angle)


def flash_position(pose: SheetPose, offset_mm: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """``(3,)`` the flash in the sheet frame (mm): the camera centre plus ``offset_mm`` (X right, Y up in the photo)."""
    offset_cam = np.array([offset_mm[0], -offset_mm[1], 0.0])
    return pose.camera_mm + pose.rotation.T @ offset_cam


def project_points(points_mm: np.ndarray, pose: SheetPose, camera_matrix: np.ndarray) -> np.ndarray:
    """``(..., 2)`` sheet points (z = 0) -> ``(..., 2)`` photo pixels."""
    p = np.concatenate([points_mm, np.zeros((*points_mm.shape[:-1], 1))], -1) @ pose.rotation.T + pose.translation
    uv = p[..., :2] / p[..., 2:3]
    return uv * np.diag(camera_matrix)[:2] + camera_matrix[:2, 2]


def sample_photo(photo: np.ndarray, uv: np.ndarray, *, valid_in: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples of ``(H, W, C)`` at ``(..., 2)`` pixel positions (OpenCV ``remap``): ``(values, inside)``.

    ``inside`` is False where the sample falls outside the photo (by half a pixel) or, given
    ``valid_in`` ``(H, W)`` bool, where any of the four pixels it reads is invalid.
    """
    cv2 = require_cv2()
    h, w = photo.shape[:2]
    shape = uv.shape[:-1]
    # remap wants a 2-D map under 32767 on each side: rows of 1024 samples.
    n = int(np.prod(shape))
    rows = -(-n // 1024)
    flat = np.zeros((rows * 1024, 2), np.float32)
    flat[:n] = uv.reshape(-1, 2)
    map_x = np.ascontiguousarray(flat[:, 0].reshape(rows, 1024))
    map_y = np.ascontiguousarray(flat[:, 1].reshape(rows, 1024))
    values = cv2.remap(np.ascontiguousarray(photo, np.float32), map_x, map_y, cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE)
    values = values.reshape(rows * 1024, -1)[:n].reshape(*shape, -1)
    u, v = uv[..., 0], uv[..., 1]
    inside = (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
    if valid_in is not None:
        bad = cv2.remap((~valid_in).astype(np.float32), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=1.0).reshape(-1)[:n].reshape(shape)
        inside &= bad <= 0.0
    return values, inside


def rectify_window(photo: np.ndarray, pose: SheetPose, camera_matrix: np.ndarray, sheet: SheetGeometry, size: int,
                   *, valid_in: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The window seen in ``photo`` as a ``(size, size, 3)`` float32 image (row 0 the window's top) and its
    ``(size, size)`` validity (seen, and valid in ``valid_in`` where given).

    Where the photo has more pixels across the window than ``size``, it is area-averaged first
    (``cv2.INTER_AREA``), so the rectified image integrates the photo as a camera of that
    resolution would, instead of aliasing.
    """
    cv2 = require_cv2()
    s = sheet.window_mm
    centres = (np.arange(size) + 0.5) / size * s - s / 2
    xx, yy = np.meshgrid(centres, -centres)
    uv = project_points(np.stack([xx, yy], -1), pose, camera_matrix)
    # Photo pixels per rectified pixel, over the window's middle row.
    mid = uv[size // 2]
    scale = float(np.median(np.linalg.norm(np.diff(mid, axis=0), axis=1))) if size > 1 else 1.0
    factor = int(math.floor(scale)) if scale >= 2 else 1
    if factor > 1:
        h, w = photo.shape[:2]
        small = (max(1, w // factor), max(1, h // factor))
        photo = cv2.resize(np.ascontiguousarray(photo, np.float32), small, interpolation=cv2.INTER_AREA)
        if valid_in is not None:
            valid_in = cv2.resize(valid_in.astype(np.float32), small, interpolation=cv2.INTER_AREA) >= 0.999
        uv = (uv + 0.5) * np.array([small[0] / w, small[1] / h]) - 0.5
    values, inside = sample_photo(photo, uv, valid_in=valid_in)
    return values.astype(np.float32), inside


def paper_points(sheet: SheetGeometry, spacing_mm: float = 1.5) -> np.ndarray:
    """``(M, 2)`` mm: points of the white band :data:`PAPER_BAND_MM` outside the window, clear of the markers
    (by 2 mm)."""
    half = sheet.window_mm / 2
    lo, hi = half + PAPER_BAND_MM[0], half + PAPER_BAND_MM[1]
    grid = np.arange(-hi, hi + 1e-9, spacing_mm)
    xx, yy = np.meshgrid(grid, grid)
    pts = np.stack([xx.ravel(), yy.ravel()], 1)
    ring = np.max(np.abs(pts), axis=1)
    pts = pts[(ring >= lo) & (ring <= hi)]
    keep = np.ones(len(pts), bool)
    for m in sheet.markers:
        mn, mx = m.corners_mm.min(0) - 2.0, m.corners_mm.max(0) + 2.0
        keep &= ~np.all((pts >= mn) & (pts <= mx), axis=1)
    return pts[keep]
