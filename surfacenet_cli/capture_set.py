"""``capture-set``'s core: one material from several flash photos of one flat surface.

Steps (:func:`capture_set`):

1. **Which photos** (:func:`collect_set`): files, or a folder's images; a folder holding
   ``cameras.json`` (:mod:`surfacenet_cli.photoset`) is a set of photos already rectified to the
   window, any other set is of the printed marker sheet (:mod:`surfacenet_cli.markers`).
2. **Geometry.** Marker path (:func:`load_marker_set`): per photo the markers are found, the
   camera's pose solved (intrinsics from the EXIF 35 mm-equivalent focal length or ``fov_deg``),
   the flash placed at the camera plus ``flash_offset_mm``, the window rectified to a square of
   ``resolution`` pixels and the white paper around it sampled (the exposure reference, albedo
   ``paper_albedo``). A photo whose markers are not found, or that was shot too steeply, is left
   out and said so; the set goes on while a photo is left. ``cameras.json`` path
   (:func:`load_cameras_set`): the photos as they are, cameras and flashes from the file.
3. **Start** (:func:`start_maps`): the network (capture's path, :func:`surfacenet_cli.capture.
   estimate_maps`) on the most frontal photo's rectified window.
4. **Fit** (:mod:`surfacenet_cli.fitting`): maps, flash power and exposures against all photos;
   a photo whose residual is far above the others' is left out.
5. **Outputs**: capture's maps, derived maps and material files named ``name``, and
   ``name.fit.json`` (:func:`fit_record`), all written in one all-or-nothing batch.

Errors are :class:`~surfacenet_cli.errors.SurfaceNetError` with one-line messages naming the file;
progress goes through callbacks. torch is imported only by step 4 (the ``[fit]`` extra).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .capture import (
    CaptureOptions,
    all_maps,
    derive_maps,
    estimate_maps,
    model_maps_for,
    planned_outputs,
    write_outputs,
)
from .conventions import MAP_NAMES
from .errors import InputError, SurfaceNetError, ToolMissingError
from .io import is_readable_image, read_focal_length_35mm, read_image
from .light import FlashEstimate
from .photoset import CAMERAS_FILE, PaperReference, PhotoSet, clipped_mask, read_cameras_json

__all__ = [
    "DEFAULT_FOV_DEG",
    "MAX_CLIPPED_SHARE",
    "SetOptions",
    "SetRecord",
    "collect_set",
    "load_cameras_set",
    "load_marker_set",
    "start_maps",
    "fit_record",
    "capture_set",
    "require_fit",
]

#: Field of view across the long side assumed when a photo has no EXIF focal length and no
#: ``--fov`` is given: a phone's main camera (26 mm equivalent: 69° across 36 mm).
DEFAULT_FOV_DEG = 2 * math.degrees(math.atan(18.0 / 26.0))
#: A photo with more of its window clipped than this is left out (over-exposed).
MAX_CLIPPED_SHARE = 0.5
#: Resolution bounds of the rectified window on the marker path (pixels on a side).
_RESOLUTION_RANGE = (64, 2048)


def require_fit():
    """The fitting core's modules, or a one-line error naming the extra that installs torch."""
    try:
        from .fitting import fit, observations, settings
    except ImportError as exc:
        if "torch" not in str(exc):
            raise
        raise ToolMissingError("capture-set and --refine fit the maps with PyTorch: pip install 'surfacenet[fit]'") \
            from None
    return fit, observations, settings


@dataclass(frozen=True)
class SetOptions:
    """Settings of one ``capture-set`` run.

    Attributes:
        output: capture's output settings (maps, format, material files; ``output_dir`` required).
        name: the material's name (file stem); ``None``: the folder's name or the first photo's stem.
        sheet: a ``sheet.json`` of the printed sheet; ``None``: the sheet ``marker-sheet`` prints.
        fov_deg: field of view across the long side, when the photos have no EXIF focal length.
        flash_offset_mm: where the flash sits from the lens, ``(X right, Y up)`` as the photo is seen.
        paper_albedo: the sheet's paper, diffuse albedo (the exposure reference).
        resolution: side of the rectified window and the maps (marker path); ``None``: the window's
            size in the most frontal photo, within 64-2048.
        seed: recorded in ``fit.json`` (the fit is deterministic).
    """

    output: CaptureOptions
    name: str | None = None
    sheet: Path | None = None
    fov_deg: float | None = None
    flash_offset_mm: tuple[float, float] = (0.0, 0.0)
    paper_albedo: float | None = None
    resolution: int | None = None
    seed: int = 0


@dataclass(frozen=True)
class SetRecord:
    """What a ``capture-set`` run did (``--json`` prints :meth:`to_json`)."""

    name: str
    outputs: dict[str, str]
    photos: list[dict[str, Any]]
    seconds: float
    geometry: str
    fit: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "status": "ok", "outputs": self.outputs, "geometry": self.geometry,
                "seconds": round(self.seconds, 3), "photos": self.photos, "fit": self.fit}


def collect_set(paths: Sequence[str | os.PathLike]) -> tuple[list[Path], Path | None, str]:
    """The set's photos (sorted within a folder), its ``cameras.json`` if a folder has one, and its default name.

    Raises:
        InputError: a path that does not exist, a folder without images, fewer than one photo.
    """
    photos: list[Path] = []
    cameras: Path | None = None
    name = ""
    for raw in paths:
        p = Path(raw)
        if p.is_dir():
            name = name or p.resolve().name
            if (p / CAMERAS_FILE).is_file():
                if cameras is not None or len(paths) > 1:
                    raise InputError(f"{p / CAMERAS_FILE}: a set with cameras.json is one folder; give only {p}")
                cameras = p / CAMERAS_FILE
                return [], cameras, name
            found = sorted(q for q in p.iterdir() if q.is_file() and not q.name.startswith(".") and is_readable_image(q))
            if not found:
                raise InputError(f"{p}: no images in this folder")
            photos += found
        elif p.is_file():
            photos.append(p)
            name = name or p.stem
        else:
            raise InputError(f"{p}: no such file or folder")
    unique: list[Path] = []
    seen: set[str] = set()
    for p in photos:
        key = os.path.realpath(p)
        if key not in seen:
            seen.add(key)
            unique.append(p)
    if not unique:
        raise InputError("no photos given")
    return unique, None, name


def _check_sizes(names: Sequence[str], shapes: Sequence[tuple[int, int]]) -> None:
    if len(set(shapes)) > 1:
        first = shapes[0]
        odd = next(i for i, s in enumerate(shapes) if s != first)
        raise InputError(f"{names[odd]}: {shapes[odd][1]}x{shapes[odd][0]} pixels, but {names[0]} is {first[1]}x{first[0]} "
                         "(after EXIF orientation): the photos of a set must come from one camera at one size and "
                         "orientation")


def load_cameras_set(json_path: Path, *, max_pixels: int | None = None) -> PhotoSet:
    """A set of rectified photos and its ``cameras.json`` (see :mod:`surfacenet_cli.photoset`)."""
    size_cm, entries = read_cameras_json(json_path)
    photos, valid, names = [], [], []
    for entry in entries:
        photo = read_image(entry.file, max_pixels=max_pixels)
        names.append(entry.file.name)
        photos.append(photo)
        valid.append(~clipped_mask(photo))
    shapes = [p.shape[:2] for p in photos]
    _check_sizes(names, shapes)
    if shapes[0][0] != shapes[0][1]:
        raise InputError(f"{json_path}: the photos are {shapes[0][1]}x{shapes[0][0]}; photos rectified to the square "
                         "window must be square")
    return PhotoSet(tuple(names), tuple(photos), tuple(valid), np.array([e.camera_cm for e in entries], np.float64),
                    np.array([e.light_cm for e in entries], np.float64), size_cm,
                    poses=tuple({} for _ in entries))


def load_marker_set(photos: Sequence[Path], *, sheet_path: Path | None = None, fov_deg: float | None = None,
                    flash_offset_mm: tuple[float, float] = (0.0, 0.0), paper_albedo: float | None = None,
                    resolution: int | None = None, max_pixels: int | None = None,
                    on_skip: Callable[[str], None] = lambda message: None) -> tuple[PhotoSet, list[dict[str, Any]]]:
    """A set of photos of the marker sheet, rectified; and a record per photo left out (with its reason).

    Raises:
        InputError: no photo has a usable view of the sheet (each photo's reason is in the message),
            photos of different sizes, a bad sheet file.
    """
    from . import markers as mk

    sheet = mk.read_sheet(sheet_path) if sheet_path is not None else mk.default_sheet()
    albedo = mk.PAPER_ALBEDO if paper_albedo is None else float(paper_albedo)
    if not 0.05 <= albedo <= 1.0:
        raise InputError(f"--paper-albedo must be between 0.05 and 1, got {albedo}")
    images, names, shapes = [], [], []
    for path in photos:
        image = read_image(path, max_pixels=max_pixels)
        images.append(image)
        names.append(path.name)
        shapes.append(image.shape[:2])
    _check_sizes(names, shapes)
    views: list[tuple[int, Any, np.ndarray]] = []
    left_out: list[dict[str, Any]] = []
    for i, (path, image) in enumerate(zip(photos, images, strict=True)):
        h, w = image.shape[:2]
        focal = read_focal_length_35mm(path) if fov_deg is None else None
        k = mk.intrinsics(w, h, focal_35mm=focal) if focal else mk.intrinsics(w, h, fov_deg=fov_deg or DEFAULT_FOV_DEG)
        found, others = mk.detect_markers(image, sheet)
        if len(found) < mk.MIN_MARKERS:
            seen = ", ".join(str(d.id) for d in found) or "none"
            extra = f"; other markers seen: {', '.join(map(str, others))}" if others else ""
            reason = (f"{len(found)} of the sheet's {len(sheet.markers)} markers found (ids {seen}{extra}); at least "
                      f"{mk.MIN_MARKERS} are needed: is the whole frame in the photo, sharp and not in glare?")
            left_out.append({"file": path.name, "excluded": True, "reason": reason})
            on_skip(f"{path}: left out: {reason}")
            continue
        try:
            pose = mk.solve_pose(found, sheet, k)
        except ValueError as exc:
            left_out.append({"file": path.name, "excluded": True, "reason": str(exc)})
            on_skip(f"{path}: left out: {exc}")
            continue
        if pose.view_angle_deg > mk.MAX_VIEW_ANGLE_DEG:
            reason = (f"shot at {pose.view_angle_deg:.0f}° from straight above; at most {mk.MAX_VIEW_ANGLE_DEG:.0f}° "
                      "(hold the phone more level over the sheet)")
            left_out.append({"file": path.name, "excluded": True, "reason": reason})
            on_skip(f"{path}: left out: {reason}")
            continue
        views.append((i, pose, k))
    if not views:
        reasons = "; ".join(f"{r['file']}: {r['reason']}" for r in left_out)
        raise InputError(f"no photo shows the marker sheet well enough: {reasons}")
    frontal = min(views, key=lambda v: v[1].view_angle_deg)
    if resolution is None:
        corners = mk.project_points(sheet.window_corners(), frontal[1], frontal[2])
        side = float(np.mean(np.linalg.norm(np.roll(corners, -1, 0) - corners, axis=1)))
        resolution = int(np.clip(round(side / 8) * 8, *_RESOLUTION_RANGE))
    elif not _RESOLUTION_RANGE[0] <= resolution <= 8192:
        raise InputError(f"--resolution must be between {_RESOLUTION_RANGE[0]} and 8192, got {resolution}")
    paper_mm = mk.paper_points(sheet)
    rect, valid, cams, lights, used, poses = [], [], [], [], [], []
    paper_values, paper_valid = [], []
    for i, pose, k in views:
        image = images[i]
        ok = ~clipped_mask(image)
        window, seen = mk.rectify_window(image, pose, k, sheet, resolution, valid_in=ok)
        values, inside = mk.sample_photo(image, mk.project_points(paper_mm, pose, k), valid_in=ok)
        rect.append(window)
        valid.append(seen)
        paper_values.append(values.astype(np.float32))
        paper_valid.append(inside)
        cams.append(pose.camera_mm / 10.0)
        lights.append(mk.flash_position(pose, flash_offset_mm) / 10.0)
        used.append(names[i])
        poses.append({"markers": list(pose.markers), "reprojection_px": round(pose.rms_px, 3),
                      "view_angle_deg": round(pose.view_angle_deg, 2),
                      "rotation": [[round(float(x), 6) for x in row] for row in pose.rotation],
                      "focal_px": round(float(k[0, 0]), 2)})
    paper = PaperReference((paper_mm / 10.0).astype(np.float32), np.stack(paper_values), np.stack(paper_valid), albedo)
    ordered = sorted(range(len(used)), key=lambda j: views[j][0])
    return PhotoSet(tuple(used[j] for j in ordered), tuple(rect[j] for j in ordered), tuple(valid[j] for j in ordered),
                    np.array([cams[j] for j in ordered]), np.array([lights[j] for j in ordered]), sheet.window_mm / 10.0,
                    PaperReference(paper.points_cm, paper.values[ordered], paper.valid[ordered], albedo),
                    tuple(poses[j] for j in ordered)), left_out


def _frontal_flash(photoset: PhotoSet, index: int) -> FlashEstimate:
    """The flash of photo ``index`` as capture's flash estimate would give it, in rectified pixels."""
    h, w = photoset.size
    per_cm = w / photoset.size_cm
    x, y, z = photoset.lights_cm[index]
    return FlashEstimate(x=w / 2 + x * per_cm, y=h / 2 - y * per_cm, height=max(z * per_cm, 1e-3), confidence=1.0)


def start_maps(generator, photoset: PhotoSet, *, tile: int | None = None, overlap: int | None = None,
               on_tile: Callable[[int, int], None] | None = None) -> tuple[dict[str, np.ndarray], int]:
    """The network's maps of the most frontal photo (capture's path; its flash from the geometry): ``(maps, index)``."""
    index = photoset.frontal_index()
    image = np.array(photoset.photos[index], dtype=np.float32)  # estimate_maps preprocesses in place
    maps, _ = estimate_maps(generator, image, maps=MAP_NAMES, tile=tile, overlap=overlap, on_tile=on_tile,
                            flash=_frontal_flash(photoset, index))
    return {name: np.array(v) for name, v in maps.items()}, index


def _observations(photoset: PhotoSet):
    import torch

    from .fitting.observations import Observations, PaperSamples

    scale = photoset.patch_scale()
    photos = torch.from_numpy(np.stack([np.moveaxis(p, -1, 0) for p in photoset.photos]).astype(np.float32))
    valid = torch.from_numpy(np.stack(photoset.valid)[:, None].astype(np.float32))
    paper = None
    if photoset.paper is not None:
        ref = photoset.paper
        paper = PaperSamples(torch.from_numpy((ref.points_cm * scale).T[:, None, :].astype(np.float32)),
                             torch.from_numpy(np.moveaxis(ref.values, -1, 1)[:, :, None, :].astype(np.float32)),
                             torch.from_numpy(ref.valid[:, None, None, :].astype(np.float32)), ref.albedo)
    return Observations(photos, valid, torch.from_numpy((photoset.cameras_cm * scale).astype(np.float32)),
                        torch.from_numpy((photoset.lights_cm * scale).astype(np.float32)), paper)


def _maps_tensor(maps: dict[str, np.ndarray]):
    import torch

    stacked = np.concatenate([np.asarray(maps[name], np.float32) for name in MAP_NAMES], axis=-1)
    return torch.from_numpy(np.ascontiguousarray(np.moveaxis(stacked, -1, 0)))[None]


def _maps_dict(tensor) -> dict[str, np.ndarray]:
    from .conventions import CHANNEL_SLICES

    arr = np.ascontiguousarray(np.moveaxis(tensor[0].numpy(), 0, -1))
    return {name: np.ascontiguousarray(arr[..., CHANNEL_SLICES[name]]) for name in MAP_NAMES}


def fit_record(photoset: PhotoSet, result, left_out: Sequence[dict[str, Any]], *, out_dir: Path,
               photo_paths: Sequence[Path], geometry: str, start: str, settings, seed: int) -> dict[str, Any]:
    """The ``fit.json`` document: per photo the pose, the exposure, the re-render RMSE and whether it was left out.

    Light model (stated in the file): ``photo_linear = exposure · power_cm2 · BRDF · cos θ / d_cm²``
    (``d_cm`` the distance to the flash in cm), i.e. ``power_cm2`` is the linear photo value a white
    Lambertian facing the flash 1 cm away would have at exposure 1, times π.
    """
    half = photoset.size_cm / 2
    rows = []
    by_name = {p.name: p for p in photo_paths}
    for k, name in enumerate(photoset.names):
        path = by_name.get(name)
        rows.append({
            "file": os.path.relpath(path, out_dir) if path is not None else name,
            "camera_cm": [round(float(v), 4) for v in photoset.cameras_cm[k]],
            "light_cm": [round(float(v), 4) for v in photoset.lights_cm[k]],
            "exposure": round(result.exposures[k], 6),
            "rmse_start": round(result.rmse_start[k], 5),
            "rmse": round(result.rmse_fit[k], 5),
            "valid_share": round(float(np.mean(photoset.valid[k])), 4),
            "excluded": bool(result.excluded[k]),
            "reason": "re-render residual far above the other photos' (blurred, moved or badly exposed?)"
            if result.excluded[k] else None,
            **(photoset.poses[k] if k < len(photoset.poses) else {}),
        })
    for entry in left_out:
        path = by_name.get(entry["file"])
        rows.append({**entry, "file": os.path.relpath(path, out_dir) if path is not None else entry["file"]})
    return {
        "format": "surfacenet-fit",
        "version": 1,
        "surfacenet_version": __version__,
        "geometry": geometry,
        "frame": "cm; origin at the window's centre, x right, y up, z towards the camera; the maps' top row is +y",
        "size_cm": photoset.size_cm,
        "resolution": list(photoset.size),
        "light": {"power_cm2": round(result.light_power * half * half, 6),
                  "model": "photo_linear = exposure * power_cm2 * BRDF * cos(theta) / d_cm^2"},
        "paper_albedo": None if photoset.paper is None else photoset.paper.albedo,
        "start": start,
        "photos": rows,
        "fit": {"iterations": result.iterations, "levels": [list(s) for s in result.levels],
                "seconds": round(result.seconds, 2), "seed": seed,
                "rmse_start": round(float(np.mean([r for r, e in zip(result.rmse_start, result.excluded, strict=True)
                                                   if not e])), 5),
                "rmse": round(float(np.mean([r for r, e in zip(result.rmse_fit, result.excluded, strict=True) if not e])),
                              5),
                "settings": _settings_json(settings)},
    }


def _settings_json(settings) -> dict[str, Any]:
    return {"caps": dict(settings.caps), "start_weight": dict(settings.start_weight),
            "smooth_weight": dict(settings.smooth_weight), "exposure_weight": settings.exposure_weight,
            "iterations": settings.iterations, "coarsest": settings.coarsest}


def capture_set(paths: Sequence[str | os.PathLike], generator, options: SetOptions, *,
                on_skip: Callable[[str], None] = lambda message: None,
                on_stage: Callable[[str], None] = lambda message: None,
                on_step: Callable[[int, int, float], None] | None = None) -> SetRecord:
    """Run ``capture-set`` (see the module docstring).

    Args:
        paths: files and/or folders (a folder with ``cameras.json`` alone).
        generator: the network (:func:`surfacenet_cli.session.load_generator`).
        options: the run's settings.
        on_skip: one line per photo left out before the fit.
        on_stage: one line as each step starts.
        on_step: the fit's progress ``(done, total, loss)``.

    Raises:
        SurfaceNetError: bad input or an unwritable output (nothing is written then).
    """
    t0 = time.perf_counter()
    fit_mod, _, settings_mod = require_fit()
    out = options.output
    if out.output_dir is None:
        raise InputError("capture-set needs an output folder (-o)")
    photos, cameras_json, default_name = collect_set(paths)
    name = options.name or default_name
    if not name or "/" in name or name.startswith("."):
        raise InputError(f"--name {name!r} is not a usable file stem")
    on_stage("reading photos")
    if cameras_json is not None:
        photoset = load_cameras_set(cameras_json, max_pixels=out.max_pixels)
        left_out: list[dict[str, Any]] = []
        photo_paths = [cameras_json.parent / n for n in photoset.names]
        geometry = "cameras.json"
    else:
        photoset, left_out = load_marker_set(photos, sheet_path=options.sheet, fov_deg=options.fov_deg,
                                             flash_offset_mm=options.flash_offset_mm,
                                             paper_albedo=options.paper_albedo, resolution=options.resolution,
                                             max_pixels=out.max_pixels, on_skip=on_skip)
        photo_paths = list(photos)
        geometry = "marker-sheet"
    for k, name_k in enumerate(photoset.names):
        share = 1.0 - float(np.mean(photoset.valid[k]))
        if share > MAX_CLIPPED_SHARE:
            on_skip(f"{name_k}: {share:.0%} of the window is clipped or unseen; it will weigh little in the fit")
    out.output_dir.mkdir(parents=True, exist_ok=True)
    planned = planned_outputs(out.output_dir / f"{name}.set", out)
    fit_json = out.output_dir / f"{name}.fit.json"
    on_stage("network start")
    start, frontal = start_maps(generator, photoset, tile=out.tile, overlap=out.overlap)
    settings = settings_mod.settings_for(photoset.count).with_(seed=options.seed)
    on_stage(f"fitting {photoset.count} photos at {photoset.size[1]}x{photoset.size[0]}")
    import torch

    with torch.no_grad():
        obs = _observations(photoset)
        start_t = _maps_tensor(start)
    # The photos live on in obs only (2048² photos are 48 MB each, twice over otherwise).
    photoset = dataclasses.replace(photoset, photos=())
    del start
    result = fit_mod.fit_maps(obs, start_t, settings, progress=on_step)
    del obs
    fitted = _maps_dict(result.maps)
    maps, map_metadata = derive_maps({k: v for k, v in fitted.items() if k in model_maps_for(all_maps(out))},
                                     all_maps(out))
    record = fit_record(photoset, result, left_out, out_dir=out.output_dir, photo_paths=photo_paths, geometry=geometry,
                        start=f"{generator.name} {generator.contract.version} on {photoset.names[frontal]}",
                        settings=settings, seed=options.seed)
    metadata = {"model": generator.name, "model_version": generator.contract.version,
                "model_sha256": generator.sha256, "source": f"capture-set of {photoset.count} photos",
                "fit": f"{fit_json.name}", "surfacenet_version": __version__}
    try:
        write_outputs(maps, planned, out, metadata, map_metadata, stem=name,
                      extra_files={fit_json: json.dumps(record, indent=1) + "\n"})
    except SurfaceNetError:
        raise
    outputs = {key: str(p.path) for key, p in planned.items()}
    outputs["fit"] = str(fit_json)
    return SetRecord(name, outputs, record["photos"], time.perf_counter() - t0, geometry,
                     {**{k: record["fit"][k] for k in ("iterations", "rmse_start", "rmse", "seconds")},
                      "resolution": list(photoset.size)})
