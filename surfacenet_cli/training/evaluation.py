"""The library behind ``surfacenet eval``: evaluation sets, predictions, the paper's metrics.

An evaluation set is a list of :class:`EvalSample` (a photo and the true maps, same size). Sets:

=====================  ====================================================================
source                 photo
=====================  ====================================================================
5-tile strips          the strip's own render tile (Deschaintre's training/test format)
des19 pairs            the first 256² tile of ``des19/input/NAME.png``: the dataset authors'
                       flash render of ``des19/gt/NAME.png`` (whose maps are resized to it)
material folders /     rendered with our renderer (:func:`datasets.render_inputs`) under a
4-tile strips          flash or natural light, with the camera effects of training (exposure,
                       white balance, noise, JPEG), seeded per material name: deterministic;
                       ``phone`` lighting: the material laid out ``PHONE_LAYOUT²`` times and
                       shot whole by a phone (:func:`datasets.render_phone_photos`), so most
                       of capture's tiles are far from the flash, as in a large photo
a split file           ``{"validation": {"des19": [...], "pbr": [...]}, ...}``: des19 names as
                       pairs (flash) or rendered (natural), pbr names rendered
=====================  ====================================================================

Predictions come from an ONNX generator run through the capture path (:func:`predict_maps`:
:mod:`surfacenet_cli.session` + :mod:`surfacenet_cli.tiling`, exactly as ``surfacenet capture``
runs it), or from a folder of map files ``{name}_{map}.{ext}`` (:func:`load_predictions`).

Metrics (:mod:`metrics`) are computed per sample and averaged per group (``des19``, ``pbr``, ...)
and over all samples, for the model and for the trivial baseline (flat normal, the photo
linearised as diffuse, roughness 0.5, specular 0.04); ``ratio`` = model / baseline.
"""

from __future__ import annotations

import json
import math
import zlib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..colorspace import srgb_to_linear
from ..conventions import MAP_NAMES, MAPS
from ..errors import DatasetError, InputError, SurfaceNetError
from . import metrics as M
from .materials import (
    IMAGE_EXTENSIONS,
    MaterialSample,
    find_materials,
    load_material,
    normalize_normals,
    read_pixels,
    stack_maps,
    unstack_maps,
)

__all__ = [
    "LIGHTINGS",
    "PHONE_LAYOUT",
    "QUALITY_BARS",
    "EvalSample",
    "EvalReport",
    "BarResult",
    "read_split",
    "resize_maps",
    "name_seed",
    "phone_layout",
    "render_photo",
    "samples_from_materials",
    "des19_pairs",
    "build_eval_set",
    "predict_maps",
    "load_predictions",
    "maps_tensor",
    "evaluate",
    "check_bars",
    "format_table",
]

LIGHTINGS: tuple[str, ...] = ("flash", "natural", "phone")

#: ``phone`` lighting: the material is laid out this many times across and down, and the whole
#: layout is one photo (1024² for 256² samples). Capture's 128-px tiles then see the flash from
#: up to ~8 tile sides away, as tiles of a 1024² photo do; a tiled layout rather than a resampled
#: one keeps the material's relief at its own scale.
PHONE_LAYOUT = 4

#: The 0.3.0 campaign's quality bars (issue 13), on the means over all materials: lighting ->
#: ``(metric, kind, limit)``. ``ratio``: model ÷ baseline ≤ limit; ``min``: model ≥ limit
#: (the flat baseline's normal correlation is 0, so no ratio exists for it).
QUALITY_BARS: dict[str, tuple[tuple[str, str, float], ...]] = {
    "flash": (*((m, "ratio", 0.8) for m in MAP_NAMES), ("rendering", "ratio", 0.6), ("normal_corr", "min", 0.5)),
    "natural": (*((m, "ratio", 0.7) for m in MAP_NAMES), ("rendering", "ratio", 0.5)),
}

_RMSE_KEYS = (*MAP_NAMES, "rendering")


@dataclass(frozen=True)
class EvalSample:
    """One evaluation item.

    Attributes:
        name: material name (also the stem of its prediction files).
        group: the data set it comes from (``des19``, ``pbr``, a folder name...).
        lighting: ``flash``, ``natural`` or ``phone``.
        photo: ``(H, W, 3)`` float32 sRGB-encoded photo in [0, 1], the model's input.
        maps: ``{map: (H, W, C) float32}`` true maps in the conventions, same H, W.
        photo_source: where the photo comes from (``strip render``, ``authors' render``,
            ``rendered (flash, seed N)``...).
    """

    name: str
    group: str
    lighting: str
    photo: np.ndarray
    maps: Mapping[str, np.ndarray]
    photo_source: str = ""


# ------------------------------------------------------------------------------ sets


def read_split(path: str | Path) -> dict:
    """Read a split file ``{"validation": {"des19": [...], "pbr": [...]}, "train": {...}, ...}``."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: split file does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: cannot read split file ({exc})") from None
    if not isinstance(doc, dict) or not any(isinstance(v, dict) for v in doc.values()):
        raise InputError(f"{path}: a split file maps subsets to {{data set: [names]}}, e.g. "
                         '{"validation": {"des19": [...], "pbr": [...]}}')
    return doc


def resize_maps(maps: Mapping[str, np.ndarray], size: tuple[int, int]) -> dict[str, np.ndarray]:
    """Resample maps to ``(H, W)`` (antialiased bilinear; normals renormalised)."""
    h, w = next(iter(maps.values())).shape[:2]
    if (h, w) == tuple(size):
        return dict(maps)
    stacked = torch.from_numpy(np.ascontiguousarray(np.moveaxis(stack_maps(maps), -1, 0)))[None]
    out = F.interpolate(stacked, size=tuple(size), mode="bilinear", align_corners=False,
                        antialias=size[0] < h or size[1] < w)[0]
    result = unstack_maps(np.ascontiguousarray(np.moveaxis(out.numpy(), 0, -1)))
    return {name: normalize_normals(v) if name == "normal" else np.clip(v, 0.0, 1.0).astype(np.float32)
            for name, v in result.items()}


def _square(maps: Mapping[str, np.ndarray], size: int | None) -> dict[str, np.ndarray]:
    """Centre-crop to a square and resample to ``size`` (None: keep the side)."""
    h, w = next(iter(maps.values())).shape[:2]
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    cropped = {name: v[top : top + side, left : left + side] for name, v in maps.items()}
    return resize_maps(cropped, (size, size)) if size is not None else cropped


def name_seed(seed: int, name: str, lighting: str) -> int:
    """The seed of a material's rendered photo under ``lighting``: ``seed`` and the crc32 of
    the name, so that adding materials to a set does not change the others' photos."""
    return (seed * 1_000_003 + zlib.crc32(f"{lighting}:{name}".encode())) % (2**62)


def phone_layout(maps: Mapping[str, np.ndarray], times: int = PHONE_LAYOUT) -> dict[str, np.ndarray]:
    """``{map: (H, W, C)}`` laid out ``times × times``: ``{map: (times·H, times·W, C)}`` (the
    ``phone`` lighting's surface)."""
    return {name: np.tile(np.asarray(v), (times, times, 1)) for name, v in maps.items()}


def render_photo(maps: Mapping[str, np.ndarray], lighting: str, seed: int) -> np.ndarray:
    """A photo of a material under our renderer: ``(H, W, 3)`` float32 sRGB in [0, 1].

    ``flash``: a flash scene over the fitted spread; ``natural``: natural illumination; both with
    the training camera effects (:func:`datasets.render_inputs`). ``phone``: the whole of
    ``maps`` shot by a phone (:func:`datasets.render_phone_photos`); pass the laid-out maps
    (:func:`phone_layout`). All drawn from ``seed``.
    """
    from .datasets import render_inputs, render_phone_photos

    if lighting not in LIGHTINGS:
        raise ValueError(f"unknown lighting {lighting!r}; valid: {', '.join(LIGHTINGS)}")
    svbrdf = torch.from_numpy(np.ascontiguousarray(np.moveaxis(stack_maps(maps), -1, 0)))[None]
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        if lighting == "phone":
            photo = render_phone_photos(svbrdf, generator=generator)
        else:
            photo = render_inputs(svbrdf, generator=generator, natural_fraction=1.0 if lighting == "natural" else 0.0)
    return np.ascontiguousarray(np.moveaxis(photo[0].numpy(), 0, -1)).astype(np.float32)


def samples_from_materials(
    materials: Iterable[MaterialSample],
    *,
    group: str,
    lighting: str = "flash",
    seed: int = 0,
    size: int | None = 256,
    use_stored_photo: bool = True,
) -> list[EvalSample]:
    """Evaluation samples of loaded materials.

    A material with a stored photo (a 5-tile strip's render) under ``flash`` lighting keeps
    it (and its own size); the others are centre-cropped square, resampled to ``size`` and
    rendered (:func:`render_photo`); under ``phone`` lighting that square is laid out
    :data:`PHONE_LAYOUT` ``²`` times first (photo and truth ``PHONE_LAYOUT · size`` wide).
    """
    out = []
    for material in materials:
        if use_stored_photo and lighting == "flash" and material.image is not None:
            maps = resize_maps(material.maps, material.image.shape[:2])
            out.append(EvalSample(material.name, group, lighting, material.image, maps, "stored render"))
            continue
        maps = _square(material.maps, size)
        if lighting == "phone":
            maps = phone_layout(maps)
        s = name_seed(seed, material.name, lighting)
        out.append(EvalSample(material.name, group, lighting, render_photo(maps, lighting, s), maps,
                              f"rendered ({lighting}, seed {s})"))
    return out


def _first_tile(path: Path) -> np.ndarray:
    pixels = read_pixels(path)
    h = pixels.shape[0]
    if pixels.shape[1] < h:
        raise DatasetError(f"{path}: input strip is {pixels.shape[1]}x{h}; expected square tiles side by side")
    tile = pixels[:, :h]
    return np.clip(np.repeat(tile, 3, axis=-1) if tile.shape[-1] == 1 else tile[..., :3], 0.0, 1.0)


def des19_pairs(
    gt_dir: str | Path,
    input_dir: str | Path,
    *,
    names: Sequence[str] | None = None,
    lighting: str = "flash",
    seed: int = 0,
    size: int | None = 256,
    group: str = "des19",
    on_skip: Callable[[str], None] | None = None,
) -> list[EvalSample]:
    """des19 materials with the authors' flash renders as photos (``lighting="flash"``).

    The true maps are resampled to the render's size (512² -> 256²). Under ``natural`` or
    ``phone`` lighting, or for a material without an authors' render, the photo is ours
    (:func:`render_photo`) at ``size``.
    """
    gt_dir, input_dir = Path(gt_dir), Path(input_dir)
    report = on_skip or (lambda message: None)
    if names is None:
        names = [p.stem for p in find_materials(gt_dir) if p.is_file()]
    out = []
    for name in names:
        gt_path = _find_image(gt_dir, name)
        if gt_path is None:
            report(f"{gt_dir / name}: no such strip")
            continue
        try:
            material = load_material(gt_path)
            input_path = _find_image(input_dir, name) if lighting == "flash" else None
            if input_path is not None:
                photo = _first_tile(input_path)
                maps = resize_maps(material.maps, photo.shape[:2])
                out.append(EvalSample(name, group, lighting, photo, maps, "authors' render"))
                continue
        except SurfaceNetError as exc:
            report(str(exc))
            continue
        if lighting == "flash":
            report(f"{name}: no authors' render in {input_dir}; rendered with ours instead")
        out.extend(samples_from_materials([material], group=group, lighting=lighting, seed=seed, size=size))
    return out


def _find_image(folder: Path, stem: str) -> Path | None:
    for ext in IMAGE_EXTENSIONS:
        for candidate in (folder / f"{stem}{ext}", folder / f"{stem}{ext.upper()}"):
            if candidate.is_file():
                return candidate
    return None


def _is_des19_root(path: Path) -> bool:
    return (path / "gt").is_dir() and (path / "input").is_dir()


def build_eval_set(
    data: str | Path,
    *,
    split: str | Path | Mapping | None = None,
    subset: str = "validation",
    lighting: str = "flash",
    seed: int = 0,
    size: int | None = 256,
    inputs: str | Path | None = None,
    on_skip: Callable[[str], None] | None = None,
) -> list[EvalSample]:
    """The evaluation set of ``data`` (see the module docstring).

    Args:
        data: with ``split``, the data root holding ``des19/`` and ``pbr/`` (and any other set
            named in the split, as a folder of strips / material folders); without, a des19
            root (``gt/`` + ``input/``), a folder of strips or material folders, or one of them.
        split: a split file (path or parsed) whose ``subset`` lists the names to use.
        lighting: ``flash``, ``natural`` or ``phone`` (see the module docstring).
        seed: seed of our renders.
        size: side of rendered samples (materials are centre-cropped square and resampled).
        inputs: a folder of photos named like the materials (des19 ``input/`` layout: the
            first square tile is the photo), paired with ``data``'s strips.
        on_skip: receives one message per skipped material.

    Raises:
        DatasetError: nothing usable; InputError: bad split file or subset.
    """
    data = Path(data)
    report = on_skip or (lambda message: None)
    if lighting not in LIGHTINGS:
        raise InputError(f"unknown lighting {lighting!r}; valid: {', '.join(LIGHTINGS)}")
    if not data.exists():
        raise DatasetError(f"{data}: no such file or folder")
    samples: list[EvalSample] = []
    if split is not None:
        doc = split if isinstance(split, Mapping) else read_split(split)
        if subset not in doc or not isinstance(doc[subset], Mapping):
            valid = ", ".join(k for k, v in doc.items() if isinstance(v, Mapping))
            raise InputError(f"split has no subset {subset!r}; valid: {valid}")
        for group, names in doc[subset].items():
            root = data / group
            if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
                raise InputError(f"split subset {subset!r} set {group!r} must be a list of names")
            if _is_des19_root(root):
                samples += des19_pairs(root / "gt", root / "input", names=names, lighting=lighting, seed=seed,
                                       size=size, group=group, on_skip=report)
            elif root.is_dir():
                samples += _load_group(root, names, group, lighting, seed, size, report)
            else:
                report(f"{root}: no such folder (set {group!r} of the split)")
    elif inputs is not None:
        samples = des19_pairs(data, inputs, lighting=lighting, seed=seed, size=size, group=data.name, on_skip=report)
    elif _is_des19_root(data):
        samples = des19_pairs(data / "gt", data / "input", lighting=lighting, seed=seed, size=size,
                              group=data.name, on_skip=report)
    else:
        samples = _load_group(data, None, data.name if data.is_dir() else data.stem, lighting, seed, size, report)
    if not samples:
        raise DatasetError(f"{data}: no usable evaluation sample")
    return samples


def _load_group(root: Path, names, group: str, lighting: str, seed: int, size: int | None,
                report: Callable[[str], None]) -> list[EvalSample]:
    candidates = find_materials(root)
    if names is not None:
        by_name = {(p.stem if p.is_file() else p.name): p for p in candidates}
        for name in names:
            if name not in by_name:
                report(f"{root / name}: not found")
        candidates = [by_name[n] for n in names if n in by_name]
    out = []
    for path in candidates:
        try:
            material = load_material(path)
        except SurfaceNetError as exc:
            report(str(exc))
            continue
        out += samples_from_materials([material], group=group, lighting=lighting, seed=seed, size=size)
    return out


# ------------------------------------------------------------------------ predictions


def predict_maps(generator, photo: np.ndarray, *, tile: int | None = None, overlap: int | None = None,
                 batch: int = 1, flips: int = 1, scales: tuple[int, ...] = (1,)) -> dict[str, np.ndarray]:
    """Run an ONNX generator on one photo exactly as ``surfacenet capture`` does
    (:func:`surfacenet_cli.capture.estimate_maps`: same pre-processing, tiling and blending).

    Args:
        generator: :class:`surfacenet_cli.session.Generator` (from ``load_generator``).
        photo: ``(H, W, 3)`` sRGB-encoded in [0, 1].
        tile, overlap, batch, flips, scales: as for ``estimate_maps``.

    Returns:
        ``{map: (H, W, C) float32}`` in the conventions.
    """
    from ..capture import estimate_maps

    image = srgb_to_linear(np.clip(np.asarray(photo, dtype=np.float32), 0.0, 1.0)).astype(np.float32)
    maps, _ = estimate_maps(generator, image, maps=MAP_NAMES, tile=tile, overlap=overlap, batch=batch,
                            flips=flips, scales=scales)
    return {name: np.array(v) for name, v in maps.items()}


def load_predictions(folder: str | Path, name: str, size: tuple[int, int]) -> dict[str, np.ndarray]:
    """Read the predicted maps ``{name}_{map}.{ext}`` of one sample from ``folder``.

    Raises:
        DatasetError: a map file is missing or its size is not ``size`` (names the file).
    """
    from .. import io as sio

    folder = Path(folder)
    maps = {}
    for map_name in MAP_NAMES:
        path = _find_image(folder, f"{name}_{map_name}")
        if path is None:
            raise DatasetError(f"{folder / (name + '_' + map_name)}.*: predicted map missing")
        values = sio.read_map(path, map_name)
        if values.shape[:2] != tuple(size):
            raise DatasetError(f"{path}: predicted map is {values.shape[1]}x{values.shape[0]}, "
                               f"the ground truth is {size[1]}x{size[0]}")
        lo, hi = MAPS[map_name].value_range
        maps[map_name] = normalize_normals(values) if map_name == "normal" else np.clip(values, lo, hi)
    return maps


# -------------------------------------------------------------------------- evaluation


@dataclass(frozen=True)
class EvalReport:
    """Per-sample metrics and their means.

    Attributes:
        lighting: of the samples.
        rows: one dict per sample: ``name``, ``group``, ``photo_source``, ``model`` and
            ``baseline`` (``{metric: value}``).
        summary: ``{group or "all": {"n", "model", "baseline", "ratio"}}`` (means over samples;
            MS-SSIM means skip NaN).
        skipped: messages about samples left out.
    """

    lighting: str
    rows: list[dict]
    summary: dict[str, dict]
    skipped: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        return {"lighting": self.lighting, "summary": self.summary, "samples": self.rows, "skipped": self.skipped}


def maps_tensor(maps: Mapping[str, np.ndarray]) -> torch.Tensor:
    """``{map: (H, W, C) float32}`` in the conventions -> ``(1, 10, H, W)`` float32, what the metrics take."""
    return torch.from_numpy(np.ascontiguousarray(np.moveaxis(stack_maps(maps), -1, 0)))[None]


def _mean(values: list[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return float(np.mean(finite)) if finite else float("nan")


def _summarise(rows: list[dict]) -> dict[str, dict]:
    groups: dict[str, list[dict]] = {}
    for row in rows:
        groups.setdefault(row["group"], []).append(row)
    if len(groups) > 1:
        groups["all"] = rows
    else:
        groups = {"all": rows}
    summary = {}
    for group, members in groups.items():
        keys = list(members[0]["model"])
        model = {k: _mean([r["model"][k] for r in members]) for k in keys}
        base = {k: _mean([r["baseline"][k] for r in members]) for k in keys}
        ratio = {k: (model[k] / base[k] if base[k] and not math.isnan(base[k]) else float("nan")) for k in keys}
        summary[group] = {"n": len(members), "model": model, "baseline": base, "ratio": ratio}
    return summary


def evaluate(
    samples: Sequence[EvalSample],
    predict: Callable[[EvalSample], Mapping[str, np.ndarray]],
    *,
    with_msssim: bool = True,
    on_sample: Callable[[int, int], None] | None = None,
) -> EvalReport:
    """Score ``predict`` on every sample against the truth, beside the trivial baseline.

    Args:
        samples: from :func:`build_eval_set` (all of one lighting).
        predict: sample -> predicted maps (same size); it may raise
            :class:`~surfacenet_cli.errors.DatasetError` to skip a sample (e.g. a missing
            prediction file), which is reported in ``skipped``.
        with_msssim: also compute MS-SSIM per map.
        on_sample: progress callback ``(done, total)``.

    Raises:
        DatasetError: when every sample was skipped.
    """
    if not samples:
        raise DatasetError("no evaluation sample")
    lighting = samples[0].lighting
    rows, skipped = [], []
    for i, sample in enumerate(samples):
        try:
            predicted = predict(sample)
        except DatasetError as exc:
            skipped.append(str(exc))
            if on_sample is not None:
                on_sample(i + 1, len(samples))
            continue
        target = maps_tensor(sample.maps)
        pred = maps_tensor(predicted)
        if pred.shape != target.shape:
            raise DatasetError(f"{sample.name}: prediction is {tuple(pred.shape[-2:])}, truth {tuple(target.shape[-2:])}")
        photo = torch.from_numpy(np.ascontiguousarray(np.moveaxis(sample.photo, -1, 0)))[None].float()
        # Model and baseline in one batch of two against the same truth.
        with torch.no_grad():
            target_renders = M.eval_renders(target).expand(2, -1, -1, -1, -1)
            pair, targets = torch.cat([pred, M.trivial_baseline(photo)]), target.expand(2, -1, -1, -1)
            both = M.svbrdf_metrics(pair, targets, with_msssim=with_msssim, target_renders=target_renders)
            both["normal_corr"] = M.normal_correlation(pair, targets)
        rows.append({
            "name": sample.name,
            "group": sample.group,
            "photo_source": sample.photo_source,
            "size": list(sample.photo.shape[:2]),
            "model": {k: float(v[0]) for k, v in both.items()},
            "baseline": {k: float(v[1]) for k, v in both.items()},
        })
        if on_sample is not None:
            on_sample(i + 1, len(samples))
    if not rows:
        raise DatasetError(f"every evaluation sample was skipped ({len(skipped)}): {skipped[0]}")
    return EvalReport(lighting=lighting, rows=rows, summary=_summarise(rows), skipped=skipped)


@dataclass(frozen=True)
class BarResult:
    """One quality bar under ``lighting``: ``kind`` ``ratio`` passes when ``value`` (model ÷
    baseline) ``<= limit``, ``min`` when ``value`` (the model's mean) ``>= limit``."""

    lighting: str
    group: str
    metric: str
    kind: str
    value: float
    limit: float

    @property
    def passed(self) -> bool:
        if math.isnan(self.value):
            return False
        return self.value <= self.limit if self.kind == "ratio" else self.value >= self.limit

    def line(self) -> str:
        verdict = "PASS" if self.passed else "FAIL"
        if self.kind == "ratio":
            return (f"{verdict} {self.lighting} {self.group} {self.metric}: "
                    f"{self.value:.3f} x baseline (bar <= {self.limit:.2f})")
        return f"{verdict} {self.lighting} {self.group} {self.metric}: {self.value:+.3f} (bar >= {self.limit:.2f})"


def check_bars(report: EvalReport, *, group: str = "all") -> list[BarResult]:
    """The quality bars (:data:`QUALITY_BARS`) on ``report``'s means of ``group`` (none for a
    lighting without bars, such as ``phone``)."""
    entry = report.summary[group]
    return [BarResult(report.lighting, group, metric, kind, entry["ratio" if kind == "ratio" else "model"][metric], limit)
            for metric, kind, limit in QUALITY_BARS.get(report.lighting, ())]


def format_table(report: EvalReport) -> str:
    """The report as text: per group, one row per metric with model, baseline and ratio."""
    lines = []
    for group, entry in report.summary.items():
        lines.append(f"{report.lighting} lighting, {group} ({entry['n']} sample{'s' if entry['n'] != 1 else ''})")
        lines.append(f"  {'metric':<20}{'model':>10}{'baseline':>10}{'ratio':>8}")
        for key in entry["model"]:
            if key in _RMSE_KEYS:
                label = f"RMSE {key}"
            else:
                label = "normal correlation" if key == "normal_corr" else key.replace("msssim_", "MS-SSIM ")
            m, b, r = entry["model"][key], entry["baseline"][key], entry["ratio"][key]
            ratio = "-" if math.isnan(r) else f"{r:.3f}"  # none for the flat normal's correlation of 0
            lines.append(f"  {label:<20}{m:>10.4f}{b:>10.4f}{ratio:>8}")
    return "\n".join(lines)
