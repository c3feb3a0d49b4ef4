"""Validation during training: the held-out set, its paper metrics, and contact sheets.

The same items ``surfacenet eval`` measures (:func:`evaluation.build_eval_set`), on the training
device; :func:`evaluate_generator` gives the score ``best.pt`` follows.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..conventions import CHANNEL_SLICES, MAP_NAMES, TOTAL_CHANNELS
from ..errors import InputError
from .step import precision_ctx

__all__ = ["ValidationSet", "build_validation_set", "capture_light_channels", "evaluate_generator", "predict_maps",
           "snapshot_indices", "validation_tiles", "write_contact_sheet"]


@dataclass
class ValidationSet:
    """Held-out materials with their input photos, on the device.

    Attributes:
        names: ``lighting/group/name`` of each item.
        lightings: ``flash`` or ``natural``, per item.
        groups: the split key of each item (``des19``, ``pbr``).
        images: ``(N, 3, s, s)`` input photos, sRGB in [0, 1].
        svbrdf: ``(N, 10, s, s)`` ground-truth maps.
        light: ``(N, 3, s, s)`` light-offset channels as capture computes them from each photo
            (:func:`surfacenet_cli.light.estimate_flash`: zeros where it finds no flash), for
            generators with light channels.
    """

    names: list[str]
    lightings: list[str]
    groups: list[str]
    images: torch.Tensor
    svbrdf: torch.Tensor
    light: torch.Tensor | None = None


def _square(t: torch.Tensor, size: int, *, svbrdf: bool) -> torch.Tensor:
    """Centre square of a ``(C, H, W)`` tensor resampled to ``size``² (:func:`datasets.crop_resize`)."""
    from .datasets import crop_resize

    _, h, w = t.shape
    side = min(h, w)
    return crop_resize(t.float(), (h - side) // 2, (w - side) // 2, side, size, svbrdf=svbrdf)


def build_validation_set(split: Mapping[str, Any] | None, root: Path, *, datasets: Sequence[str], size: int,
                         device: torch.device, lightings: Sequence[str] = ("flash",), seed: int = 0,
                         max_items: int | None = None) -> ValidationSet:
    """The ``split["validation"]`` materials of the sets in ``datasets``, as ``surfacenet eval`` sees them.

    Items come from :func:`evaluation.build_eval_set` (des19: the dataset authors' flash renders
    under ``flash``; pbr and natural light: our renderer with the training camera effects, seeded
    per material name), so validation during training and ``make eval`` measure the same thing.
    Photos and maps are centre-cropped square and resampled to ``size``; ``max_items`` keeps the
    first items of each lighting.
    """
    from .evaluation import build_eval_set
    from .materials import stack_maps

    if split is None:
        raise InputError("validation needs data.split_file (or set validation.every=0)")
    available = split.get("validation", {})
    missing = [k for k in datasets if k not in available]
    if missing:
        raise InputError(f"validation dataset(s) {', '.join(missing)} not in the split's validation sets "
                         f"({', '.join(available) or 'none'})")
    subset = {"validation": {k: available[k] for k in datasets}}
    names, lights, groups, images, maps = [], [], [], [], []
    for lighting in lightings:
        samples = build_eval_set(root, split=subset, subset="validation", lighting=lighting, seed=seed, size=size)
        for sample in samples[: max_items or None]:
            photo = torch.from_numpy(np.ascontiguousarray(sample.photo.transpose(2, 0, 1)))
            stacked = torch.from_numpy(np.ascontiguousarray(stack_maps(sample.maps).transpose(2, 0, 1)))
            names.append(f"{lighting}/{sample.group}/{sample.name}")
            lights.append(lighting)
            groups.append(sample.group)
            images.append(_square(photo, size, svbrdf=False).clamp(0, 1))
            maps.append(_square(stacked, size, svbrdf=True))
    return ValidationSet(names, lights, groups, torch.stack(images).to(device), torch.stack(maps).to(device),
                         torch.stack([torch.from_numpy(capture_light_channels(image.numpy())) for image in images])
                         .to(device))


def capture_light_channels(photo: np.ndarray) -> np.ndarray:
    """``(3, H, W)`` float32 light channels of an sRGB ``(3, H, W)`` photo in [0, 1], estimated
    as capture estimates them (:func:`surfacenet_cli.light.estimate_flash`; zeros: none found)."""
    from ..colorspace import srgb_to_linear
    from ..light import estimate_flash, light_channels

    linear = srgb_to_linear(np.ascontiguousarray(photo.transpose(1, 2, 0), dtype=np.float32)).astype(np.float32)
    channels = light_channels(*linear.shape[:2], estimate_flash(linear))
    return np.ascontiguousarray(channels.transpose(2, 0, 1))


def validation_tiles(config: Mapping[str, Any], step: int) -> tuple[int, int]:
    """``(tile, overlap)`` that validation runs the generator at, at ``step`` of a run of ``config``.

    ``validation.tile``: ``0`` (or absent) = the whole image at once, ``(0, 0)``; an integer =
    that tile side; ``"trained"`` = the largest crop side the run has trained at by ``step``
    (:func:`export.trained_tile`, the tile ``surfacenet export`` advises). ``validation.overlap``
    ``None`` (or absent) = :func:`export.default_overlap` of the side.

    Raises:
        InputError: a tile that is not 0, ``"trained"`` or a positive multiple of 8, or an
            overlap that is not an integer in [0, tile / 2).
    """
    from .export import default_overlap, trained_tile

    val = config.get("validation") or {}
    tile, overlap = val.get("tile", 0), val.get("overlap")
    if tile == "trained":
        tile = trained_tile({"config": config, "step": step})[0]
    if isinstance(tile, bool) or not isinstance(tile, int) or tile < 0 or tile % 8:
        raise InputError(f'config validation.tile must be 0 (whole image), "trained" or a positive multiple of 8; '
                         f"got {tile!r}")
    if tile == 0:
        return 0, 0
    if overlap is None:
        overlap = default_overlap(tile)
    if isinstance(overlap, bool) or not isinstance(overlap, int) or not 0 <= 2 * overlap < tile:
        raise InputError(f"config validation.overlap must be null or an integer in [0, tile/2) (tile {tile}); "
                         f"got {overlap!r}")
    return tile, overlap


@torch.no_grad()
def predict_maps(generator: nn.Module, images: torch.Tensor, light: torch.Tensor | None, *, device: torch.device,
                 precision: str, batch_size: int = 4, tile: int = 0, overlap: int = 0) -> torch.Tensor:
    """The generator's ``(N, 10, H, W)`` float32 maps of ``images`` ``(N, 3, H, W)`` sRGB in [0, 1].

    ``light``: ``(N, C, H, W)`` light channels for a generator with light channels (``None``: light
    unknown, zeros). ``tile`` 0 runs each batch of whole images; a positive ``tile`` runs every
    image the way ``surfacenet capture`` does (:func:`surfacenet_cli.tiling.tiled_inference` with
    ``overlap``, reflect padding, ``batch_size`` tiles per call, then
    :func:`surfacenet_cli.session.finish_maps`: maps clipped to their ranges, normals unit length).
    """
    from .networks.generator import with_light

    light_channels = int(getattr(generator, "light_channels", 0))
    if tile <= 0:
        preds = []
        for i in range(0, images.shape[0], batch_size):
            x = images[i: i + batch_size] * 2.0 - 1.0
            if light_channels:
                x = with_light(x, None if light is None else light[i: i + batch_size], light_channels)
            with precision_ctx(device, precision):
                preds.append(generator(x).float())
        return torch.cat(preds)

    from ..session import finish_maps
    from ..tiling import plan_tiles, tiled_inference

    def infer(batch: np.ndarray) -> np.ndarray:
        with precision_ctx(device, precision):
            return generator(torch.from_numpy(batch).to(device)).float().cpu().numpy()

    out = []
    for i in range(images.shape[0]):
        photo = (images[i].float().cpu().numpy() * 2.0 - 1.0).transpose(1, 2, 0)
        extra = None
        if light_channels:
            field = (np.zeros((light_channels, *photo.shape[:2]), np.float32) if light is None
                     else light[i].float().cpu().numpy())
            extra = lambda rows, cols, field=field: field[:, rows][:, :, cols]  # noqa: E731
        grid = plan_tiles(photo.shape[0], photo.shape[1], tile=tile, overlap=overlap, multiple_of=8)
        stack = np.ascontiguousarray(tiled_inference(np.ascontiguousarray(photo), grid, infer,
                                                     out_channels=TOTAL_CHANNELS,
                                                     batch=batch_size, extra=extra))
        finish_maps(stack, MAP_NAMES)
        out.append(torch.from_numpy(stack.transpose(2, 0, 1).copy()))
    return torch.stack(out).to(images.device)


@torch.no_grad()
def evaluate_generator(generator: nn.Module, vset: ValidationSet, *, device: torch.device, precision: str,
                       batch_size: int = 4, tile: int = 0, overlap: int = 0) -> dict[str, Any]:
    """Mean paper metrics (:func:`metrics.svbrdf_metrics`) and the normal correlation
    (:func:`metrics.normal_correlation`, ``normal_corr``) per lighting, per group and over all items,
    of the generator's maps (:func:`predict_maps`: whole images, or tiled as capture tiles).

    Returns ``{lighting: {"all": {metric: mean}, "<group>": {...}}, ..., "score": s}`` where ``s`` is
    the mean over lightings of the all-items rendering RMSE (lower is better; ``best.pt`` follows it).
    """
    from .metrics import normal_correlation, svbrdf_metrics

    pred = predict_maps(generator, vset.images, vset.light, device=device, precision=precision,
                        batch_size=batch_size, tile=tile, overlap=overlap)
    per_item = svbrdf_metrics(pred, vset.svbrdf)
    per_item["normal_corr"] = normal_correlation(pred, vset.svbrdf)
    out: dict[str, Any] = {}
    for lighting in dict.fromkeys(vset.lightings):
        table = {}
        for group in ["all", *dict.fromkeys(g for g, li in zip(vset.groups, vset.lightings, strict=True)
                                             if li == lighting)]:
            mask = torch.tensor([li == lighting and (group == "all" or g == group)
                                 for g, li in zip(vset.groups, vset.lightings, strict=True)], device=pred.device)
            table[group] = {k: round(float(v[mask].float().nanmean()), 6) for k, v in per_item.items()}
        out[lighting] = table
    out["score"] = round(float(np.mean([out[li]["all"]["rendering"] for li in dict.fromkeys(vset.lightings)])), 6)
    if tile:
        out["tile"] = [int(tile), int(overlap)]
    return out


def snapshot_indices(count: int, items: int) -> list[int]:
    """``items`` indices spread evenly over ``count`` items (first and last included)."""
    if items <= 0 or count == 0:
        return []
    if items >= count:
        return list(range(count))
    return sorted({round(i * (count - 1) / (items - 1)) for i in range(items)}) if items > 1 else [0]


def _display(svbrdf: torch.Tensor) -> list[torch.Tensor]:
    """Maps -> displayable ``(3, H, W)`` tiles in [0, 1]: sRGB albedos, (n+1)/2 normals, grey roughness."""
    from ..rendering.render import linear_to_srgb

    d = svbrdf[CHANNEL_SLICES["diffuse"]]
    n = svbrdf[CHANNEL_SLICES["normal"]]
    r = svbrdf[CHANNEL_SLICES["roughness"]]
    s = svbrdf[CHANNEL_SLICES["specular"]]
    return [linear_to_srgb(d.clamp(0, 1)), (n + 1) / 2, r.expand(3, -1, -1), linear_to_srgb(s.clamp(0, 1))]


def write_contact_sheet(path: str | Path, images: torch.Tensor, pred: torch.Tensor, target: torch.Tensor) -> Path:
    """One row per item: input photo | predicted diffuse, normal, roughness, specular | true ones.

    ``images`` ``(N, 3, H, W)`` sRGB in [0, 1]; ``pred``/``target`` ``(N, 10, H, W)``. 8-bit PNG,
    written atomically.
    """
    import OpenImageIO as oiio

    rows = []
    for i in range(images.shape[0]):
        tiles = [images[i].float(), *_display(pred[i].float()), *_display(target[i].float())]
        rows.append(torch.cat([t.clamp(0, 1).cpu() for t in tiles], dim=2))
    sheet = np.ascontiguousarray((torch.cat(rows, dim=1).permute(1, 2, 0).numpy() * 255.0 + 0.5).astype(np.uint8))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    out = oiio.ImageOutput.create(str(tmp))
    if out is None:
        raise OSError(f"{path}: cannot create image writer ({oiio.geterror()})")
    try:
        spec = oiio.ImageSpec(sheet.shape[1], sheet.shape[0], 3, "uint8")
        ok = out.open(str(tmp), spec) and out.write_image(sheet)
        error = out.geterror()
        out.close()
        if not ok:
            raise OSError(f"{path}: cannot write contact sheet ({error})")
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    return path
