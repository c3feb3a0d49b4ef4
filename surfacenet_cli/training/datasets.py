"""Torch datasets for training and validation, and the on-the-fly input renderer.

Items are dicts::

    {"svbrdf": (10, S, S) float32 in the conventions (surfacenet_cli.conventions),
     "image":  (3, S, S) float32 photo, sRGB-encoded in [0, 1]   (when the dataset makes one),
     "name":   str}

Real photos without ground truth yield ``{"image", "name"}`` only.

Augmentation (:func:`augment`) crops a random window (random scale: the window is
``scale * S`` source pixels, resampled to ``S``), flips and rotates by multiples of 90°, applying
the same geometry to the maps and to any stored photo. Normals are vectors in the image plane
(x right, y up, row 0 at the top), so they turn with the image: a horizontal flip negates
``n_x``, a vertical flip ``n_y``, and a counter-clockwise quarter turn maps
``(n_x, n_y) -> (-n_y, n_x)``. Optionally it also recolours the diffuse albedo
(:func:`recolour_albedo`: saturation and brightness, log-uniform), since the procedural and
scanned materials rarely reach the near-white or strongly saturated albedos of real surfaces.

Inputs are rendered either per sample on the CPU (``image="render"``) or, faster on a GPU, per
batch on the device: build the dataset with ``image="none"`` and call :func:`render_inputs` on
each batch of maps.
"""

from __future__ import annotations

import functools
import math
import os
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset, IterableDataset, get_worker_info

from ..colorspace import REC709_LUMA
from ..conventions import CHANNEL_SLICES, TOTAL_CHANNELS
from ..errors import DatasetError, SurfaceNetError
from ..rendering import render as _render
from .materials import IMAGE_EXTENSIONS, MaterialSample, load_materials

__all__ = [
    "ImageMode",
    "Geometry",
    "apply_geometry",
    "random_geometry",
    "random_window",
    "crop_resize",
    "recolour_albedo",
    "lift_roughness",
    "augment",
    "render_inputs",
    "render_phone_photos",
    "metered_highlight_gain",
    "metering_samples",
    "METERING_STRIDE",
    "MaterialDataset",
    "ProceduralDataset",
    "RealPhotoDataset",
    "list_images",
]

#: Where an item's ``image`` comes from: rendered on the CPU per sample, the material's stored
#: photo (a 5-tile strip's render), or none (maps only; render per batch with render_inputs).
ImageMode = Literal["render", "stored", "none"]
_IMAGE_MODES = ("render", "stored", "none")

_NX = CHANNEL_SLICES["normal"].start
_NY = _NX + 1


# ------------------------------------------------------------------------------- geometry


@dataclass(frozen=True)
class Geometry:
    """A flip/rotation of the image grid: horizontal flip, then vertical flip, then ``quarter_turns``
    counter-clockwise quarter turns (as displayed, row 0 at the top)."""

    hflip: bool = False
    vflip: bool = False
    quarter_turns: int = 0


def apply_geometry(x: torch.Tensor, geometry: Geometry, *, svbrdf: bool) -> torch.Tensor:
    """Flip/rotate ``(..., C, H, W)``; when ``svbrdf`` is True (C = 10) the normals turn too.

    Returns a new tensor (the input is not modified).
    """
    if svbrdf and x.shape[-3] != TOTAL_CHANNELS:
        raise ValueError(f"svbrdf must have {TOTAL_CHANNELS} channels, got shape {tuple(x.shape)}")
    out = x
    if geometry.hflip:
        out = out.flip(-1)
        if svbrdf:
            out = out.clone()
            out[..., _NX, :, :] = -out[..., _NX, :, :]
    if geometry.vflip:
        out = out.flip(-2)
        if svbrdf:
            out = out.clone()
            out[..., _NY, :, :] = -out[..., _NY, :, :]
    k = geometry.quarter_turns % 4
    if k:
        # torch.rot90 over (rows, columns) turns the picture counter-clockwise as displayed.
        out = torch.rot90(out, k, dims=(-2, -1))
        if svbrdf:
            nx, ny = out[..., _NX, :, :].clone(), out[..., _NY, :, :].clone()
            c, s = ((1, 0), (0, 1), (-1, 0), (0, -1))[k]
            out = out.clone()
            out[..., _NX, :, :] = c * nx - s * ny
            out[..., _NY, :, :] = s * nx + c * ny
    return out if out is not x else x.clone()


def random_geometry(generator: torch.Generator | None, *, flips: bool = True, rotations: bool = True) -> Geometry:
    """A uniformly random element of the flip/rotation group allowed."""
    draws = torch.randint(0, 2, (2,), generator=generator).tolist()
    turns = int(torch.randint(0, 4, (1,), generator=generator).item())
    return Geometry(
        hflip=bool(draws[0]) and flips,
        vflip=bool(draws[1]) and flips,
        quarter_turns=turns if rotations else 0,
    )


def random_window(
    height: int,
    width: int,
    crop_size: int,
    scale_range: tuple[float, float],
    generator: torch.Generator | None,
) -> tuple[int, int, int]:
    """A random square window ``(top, left, side)`` of a ``height x width`` image.

    ``side = round(scale * crop_size)`` with ``scale`` log-uniform in ``scale_range``, capped at the
    image's smaller side (a smaller image is then upsampled to the crop).
    """
    lo, hi = scale_range
    if not 0 < lo <= hi:
        raise ValueError(f"scale_range must satisfy 0 < low <= high, got {scale_range}")
    u = float(torch.rand((), generator=generator))
    scale = math.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * u)
    side = max(1, min(round(scale * crop_size), height, width))
    top = int(torch.randint(0, height - side + 1, (1,), generator=generator))
    left = int(torch.randint(0, width - side + 1, (1,), generator=generator))
    return top, left, side


def crop_resize(x: torch.Tensor, top: int, left: int, side: int, size: int, *, svbrdf: bool = False) -> torch.Tensor:
    """Crop ``(C, H, W)`` to the square window and resample it to ``size`` (antialiased bilinear);
    normals are renormalised when ``svbrdf`` is True."""
    out = x[..., top : top + side, left : left + side].float()
    if side != size:
        out = F.interpolate(out[None], size=(size, size), mode="bilinear", align_corners=False,
                            antialias=side > size)[0]
        if svbrdf:
            out = _renormalise(out)
    return out.contiguous()


def _renormalise(svbrdf: torch.Tensor) -> torch.Tensor:
    sl = CHANNEL_SLICES["normal"]
    normal = svbrdf[..., sl, :, :]
    normal = torch.cat([normal[..., :2, :, :], normal[..., 2:3, :, :].clamp_min(1e-3)], dim=-3)
    out = svbrdf.clone()
    out[..., sl, :, :] = normal / normal.norm(dim=-3, keepdim=True)
    for name in ("diffuse", "roughness", "specular"):
        out[..., CHANNEL_SLICES[name], :, :] = out[..., CHANNEL_SLICES[name], :, :].clamp(0.0, 1.0)
    return out


#: Brightest albedo :func:`recolour_albedo` lets its gain produce (the near-white of paper or snow).
ALBEDO_CEILING = 0.95


def recolour_albedo(svbrdf: torch.Tensor, gain: float, saturation: float) -> torch.Tensor:
    """The maps with the diffuse albedo's saturation and brightness changed; a new tensor.

    Each pixel's colour ``d`` (linear) becomes ``l + saturation · (d − l)`` around its luminance
    ``l`` (Rec. 709 weights), clipped to [0, 1], then times ``gain``. The gain is lowered where
    needed so that the 99.5th percentile of the result stays at or below
    :data:`ALBEDO_CEILING` (a brightened material keeps its texture instead of clipping to a flat
    white). Other maps are unchanged.

    Args:
        svbrdf: ``(10, H, W)`` maps in the conventions.
        gain, saturation: positive factors; 1 and 1 return an unchanged copy.
    """
    out = svbrdf.clone()
    sl = CHANNEL_SLICES["diffuse"]
    d = out[sl]
    if saturation != 1.0:
        weights = torch.tensor(REC709_LUMA, dtype=d.dtype, device=d.device)[:, None, None]
        lum = (d * weights).sum(0, keepdim=True)
        d = (lum + saturation * (d - lum)).clamp(0.0, 1.0)
    if gain > 1.0:
        top = float(torch.quantile(d.amax(0).flatten().float(), 0.995))
        gain = min(gain, max(1.0, ALBEDO_CEILING / max(top, 1e-6)))
    out[sl] = (d * gain).clamp(0.0, 1.0)
    return out


def with_normals(svbrdf: torch.Tensor, normals: torch.Tensor | None) -> torch.Tensor:
    """The maps with their normal map replaced; a new tensor.

    Giving a material the relief of another (or none) breaks the correlation between albedo
    patterns and relief that most scanned and artist materials have (dark grooves, bright
    ridges), so the network has to read relief from the shading of the photo rendered from these
    maps instead of guessing it from the albedo.

    Args:
        svbrdf: ``(10, H, W)`` maps in the conventions.
        normals: ``(3, H, W)`` unit normals (the conventions' tangent space), or None for the flat
            normal ``(0, 0, 1)`` everywhere.
    """
    out = svbrdf.clone()
    sl = CHANNEL_SLICES["normal"]
    if normals is None:
        out[sl] = 0.0
        out[sl.start + 2] = 1.0
    else:
        if normals.shape != out[sl].shape:
            raise ValueError(f"normals must be {tuple(out[sl].shape)}, got {tuple(normals.shape)}")
        out[sl] = normals
    return out


def lift_roughness(svbrdf: torch.Tensor, offset: torch.Tensor | float) -> torch.Tensor:
    """The maps with the roughness used as ``o + (1 − o)·r``; a new tensor.

    This is how the des19 authors' renderer uses a stored roughness ``r``
    (:attr:`fidelity.FidelityConvention.roughness_offset`, fitted ``o ≈ 0.05``): rendering lifted
    maps reproduces their photos, whose highlights are never as sharp as ``r`` alone would give.
    ``o = 0`` returns the maps' values exactly.

    Args:
        svbrdf: ``(B, 10, H, W)`` or ``(10, H, W)`` maps in the conventions.
        offset: ``o`` in [0, 1), one number or one per item ``(B,)``.
    """
    out = svbrdf.clone()
    sl = CHANNEL_SLICES["roughness"]
    o = torch.as_tensor(offset, dtype=svbrdf.dtype, device=svbrdf.device)
    if o.ndim == 1:
        o = o.view(-1, *([1] * (svbrdf.ndim - 1)))
    out[..., sl, :, :] = o + (1 - o) * svbrdf[..., sl, :, :]
    return out


#: Roughness values are kept this far inside (0, 1) before the logit (1 / 0 would be infinite).
_LOGIT_EPS = 1e-3


def shift_roughness(svbrdf: torch.Tensor, shift: torch.Tensor | float) -> torch.Tensor:
    """The maps with the roughness moved by ``shift`` in logit space: ``σ(logit(r) + shift)``; a new tensor.

    The map keeps its pattern and order (a monotone remap, no clipping), and stays in (0, 1);
    ``shift = 0`` returns the roughness as it was (up to keeping it in [1e-3, 1 − 1e-3]). A
    training photo rendered from the shifted maps shows the shifted roughness, so a material's
    look alone no longer tells its roughness (``data.augment.roughness_shift``).

    Args:
        svbrdf: ``(B, 10, H, W)`` or ``(10, H, W)`` maps in the conventions.
        shift: one number or one per item ``(B,)``.
    """
    out = svbrdf.clone()
    sl = CHANNEL_SLICES["roughness"]
    t = torch.as_tensor(shift, dtype=svbrdf.dtype, device=svbrdf.device)
    if t.ndim == 1:
        t = t.view(-1, *([1] * (svbrdf.ndim - 1)))
    r = svbrdf[..., sl, :, :].clamp(_LOGIT_EPS, 1.0 - _LOGIT_EPS)
    out[..., sl, :, :] = torch.sigmoid(torch.logit(r) + t)
    return out


def _log_uniform(lo: float, hi: float, generator: torch.Generator | None) -> float:
    u = float(torch.rand((), generator=generator))
    return math.exp(math.log(lo) + u * (math.log(hi) - math.log(lo)))


def augment(
    svbrdf: torch.Tensor,
    image: torch.Tensor | None = None,
    *,
    crop_size: int,
    generator: torch.Generator | None = None,
    scale_range: tuple[float, float] = (1.0, 1.0),
    flips: bool = True,
    rotations: bool = True,
    albedo_gain: tuple[float, float] = (1.0, 1.0),
    albedo_saturation: tuple[float, float] = (1.0, 1.0),
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Random window, flips and quarter turns, the same for the maps and the photo; optionally a
    random albedo recolouring (maps only, so not with a stored photo).

    Args:
        svbrdf: ``(10, H, W)`` maps in the conventions.
        image: optional ``(3, h, w)`` photo of the same material; it may have another resolution
            than the maps (the window is taken at the same relative position).
        crop_size: output side S.
        albedo_gain, albedo_saturation: log-uniform ranges of :func:`recolour_albedo`'s factors;
            ``(1, 1)`` (the default) draws nothing and leaves the albedo alone.

    Returns:
        ``((10, S, S) float32, (3, S, S) float32 or None)``.

    Raises:
        ValueError: a recolouring range together with a stored photo (they would disagree).
    """
    h, w = svbrdf.shape[-2:]
    top, left, side = random_window(h, w, crop_size, scale_range, generator)
    geometry = random_geometry(generator, flips=flips, rotations=rotations)
    maps = apply_geometry(crop_resize(svbrdf, top, left, side, crop_size, svbrdf=True), geometry, svbrdf=True)
    photo = None
    if image is not None:
        ih, iw = image.shape[-2:]
        fy, fx = ih / h, iw / w
        itop, ileft = round(top * fy), round(left * fx)
        iside = max(1, min(round(side * fy), ih - itop, iw - ileft))
        photo = apply_geometry(crop_resize(image, itop, ileft, iside, crop_size), geometry, svbrdf=False)
        photo = photo.clamp(0.0, 1.0)
    recolour = tuple(albedo_gain) != (1.0, 1.0) or tuple(albedo_saturation) != (1.0, 1.0)
    if recolour:
        if image is not None:
            raise ValueError("albedo recolouring would no longer match the stored photo")
        saturation = _log_uniform(*albedo_saturation, generator)
        gain = _log_uniform(*albedo_gain, generator)
        maps = recolour_albedo(maps, gain, saturation)
    return maps, photo


# ---------------------------------------------------------------------------- rendering


#: Metering a tiled photo renders 1 / METERING_STRIDE² of the crop's pixels (see metered_highlight_gain).
METERING_STRIDE: int = 2


def _camera(b: int, generator: torch.Generator | None, device: torch.device,
            photo_options: dict) -> tuple[_render.PhotoParams, torch.Generator]:
    """A batch's camera settings and its sensor-noise generator (on ``device``, seeded by one draw
    from ``generator``), drawn in that order after the scenes."""
    params = _render.sample_photo_params(b, generator=generator, device=device, **photo_options)
    noise_seed = int(torch.randint(0, 2**62, (1,), generator=generator))
    return params, torch.Generator(device=device).manual_seed(noise_seed)


def render_inputs(
    svbrdf: torch.Tensor,
    *,
    generator: torch.Generator | None = None,
    natural_fraction: float = 0.0,
    spread=None,
    placement: _render.TilePlacement | dict | None = None,
    photo: bool = True,
    return_scenes: bool = False,
    **photo_options,
) -> torch.Tensor | tuple[torch.Tensor, _render.TileScenes]:
    """Training photos of a batch of materials under random scenes, on the maps' device.

    Scenes come from :func:`render.sample_tile_scenes` (flash over the fitted spread; natural
    light for ``natural_fraction`` of the items), camera settings from
    :func:`render.sample_photo_params` (exposure, white balance, highlight protection, sensor
    noise, JPEG), and the radiance becomes a photo through :func:`render.to_photo`.

    With a ``placement`` (:class:`render.TilePlacement`, or a dict of its fields as in a config's
    ``data.scenes.placement``), a flash photo is the tile of a larger phone photo: the crop is
    rendered under the phone's scene moved and scaled to the tile (exactly the crop of a render of
    the whole photo), and the highlight protection is metered on the whole photo
    (:func:`metered_highlight_gain`), so every tile of a photo gets the same gain. ``None`` draws
    exactly the photos drawn before placement existed.

    Args:
        svbrdf: ``(B, 10, H, W)`` maps (any device; rendering runs there in float32).
        generator: a CPU ``torch.Generator``: every random draw comes from it, so a seed fixes
            the batch's photos (the sensor noise is drawn on the device from a seed taken from
            it).
        natural_fraction: share of items lit by natural light instead of the flash.
        spread: a :class:`render.FlashSpread` (default: the fitted one).
        placement: see above.
        photo: False returns the linear radiance instead of a photo.
        return_scenes: also return the :class:`render.TileScenes` rendered under.
        **photo_options: passed to :func:`render.sample_photo_params` (e.g. ``jpeg_probability``).

    Returns:
        ``(B, 3, H, W)`` float32 sRGB photo in [0, 1] (or linear radiance); with
        ``return_scenes``, ``(photo, scenes)``.

    Raises:
        InputError: a placement dict with an unknown key or a bad value.
    """
    if svbrdf.ndim != 4 or svbrdf.shape[1] != TOTAL_CHANNELS:
        raise ValueError(f"svbrdf must be (B, {TOTAL_CHANNELS}, H, W), got {tuple(svbrdf.shape)}")
    device = svbrdf.device
    b = svbrdf.shape[0]
    kwargs = {} if spread is None else {"spread": spread}
    placement = _render.TilePlacement.coerce(placement)
    scenes = _render.sample_tile_scenes(b, generator=generator, device=device, natural_fraction=natural_fraction,
                                        placement=placement, **kwargs)
    radiance = _render.render(svbrdf, scenes.tile)
    if not photo:
        return (radiance.float(), scenes) if return_scenes else radiance.float()
    params, noise_generator = _camera(b, generator, device, photo_options)
    settings = params.as_kwargs()
    if placement is not None and params.clip_budget is not None:
        gain = metered_highlight_gain(svbrdf, scenes, radiance, params)
        settings.update(exposure=params.exposure * gain, clip_budget=None)
    out = _render.to_photo(radiance, generator=noise_generator, **settings)
    return (out, scenes) if return_scenes else out


def render_phone_photos(
    svbrdf: torch.Tensor,
    *,
    generator: torch.Generator | None = None,
    spread=None,
    placement: _render.TilePlacement | None = None,
    **photo_options,
) -> torch.Tensor:
    """Whole phone photos of a batch of materials: what ``surfacenet capture`` is given for a
    large surface, most of whose tiles never contain the flash's highlight.

    The phone is the one of tile-faithful training (:class:`render.TilePlacement`): camera above
    the photo's centre, the flash beside the lens (``placement.height_ratio``), a field of view
    across the photo drawn in ``placement.fov_range_deg``, the fitted spread's flash offsets and
    irradiance below the flash. The maps span the whole photo (lay a material out ``n × n`` for a
    photo ``n`` times its side), and the camera effects (exposure, white balance, highlight
    protection metered on the whole photo, noise, JPEG) are those of :func:`render_inputs`.

    Args:
        svbrdf: ``(B, 10, H, W)`` maps of the whole photo (any device; float32 rendering there).
        generator: a CPU ``torch.Generator``; every draw comes from it.
        spread: a :class:`render.FlashSpread` (default: the fitted one, ambient light included).
        placement: the phone's geometry (default :class:`render.TilePlacement`'s); only its
            ``fov_range_deg`` and ``height_ratio`` are used.
        **photo_options: passed to :func:`render.sample_photo_params`.

    Returns:
        ``(B, 3, H, W)`` float32 sRGB photo in [0, 1].
    """
    if svbrdf.ndim != 4 or svbrdf.shape[1] != TOTAL_CHANNELS:
        raise ValueError(f"svbrdf must be (B, {TOTAL_CHANNELS}, H, W), got {tuple(svbrdf.shape)}")
    device, b = svbrdf.device, svbrdf.shape[0]
    base = placement if placement is not None else _render.TilePlacement()
    # Every item a tile of a larger photo (any k > 1 gives the phone's scene; the whole-photo
    # scene, ``photo``, does not depend on k or on where the tile is).
    phone = _render.TilePlacement(centre_probability=0.0, scale_range=(2.0, 2.0),
                                  fov_range_deg=base.fov_range_deg, height_ratio=base.height_ratio)
    kwargs = {} if spread is None else {"spread": spread}
    scenes = _render.sample_tile_scenes(b, generator=generator, device=device, placement=phone, **kwargs)
    radiance = _render.render(svbrdf, scenes.photo)
    params, noise_generator = _camera(b, generator, device, photo_options)
    # The radiance is the whole photo's, so to_photo meters the highlight protection on it.
    return _render.to_photo(radiance, generator=noise_generator, **params.as_kwargs())


@functools.lru_cache(maxsize=16)
def _metering_order(height: int, width: int, count: int) -> torch.Tensor:
    # A fixed pseudo-random order, so a photo's gain depends on its maps and scene only.
    return torch.randperm(height * width, generator=torch.Generator().manual_seed(height * 100003 + width))[:count]


def metering_samples(svbrdf: torch.Tensor, stride: int = METERING_STRIDE) -> torch.Tensor:
    """Maps of a stand-in for the whole photo: ``1 / stride²`` of the crop's pixels, shuffled.

    Shape: ``(B, 10, H, W)`` in, ``(B, 10, H // stride, W // stride)`` out; every output pixel is
    one input pixel (a fixed pseudo-random choice and order, the same for every item).
    """
    b, c, h, w = svbrdf.shape
    ph, pw = max(h // stride, 1), max(w // stride, 1)
    order = _metering_order(h, w, ph * pw).to(svbrdf.device)
    return svbrdf.flatten(2)[:, :, order].reshape(b, c, ph, pw)


def metered_highlight_gain(
    svbrdf: torch.Tensor,
    scenes: _render.TileScenes,
    radiance: torch.Tensor,
    params: _render.PhotoParams,
    *,
    stride: int = METERING_STRIDE,
) -> torch.Tensor:
    """Highlight-protection gains metered on the whole photo each crop is a tile of.

    A phone exposes the whole photo, so a tile far from the flash gets the same (darkening) gain
    as the one under it. Where the crop is the photo (``scale == 1``) the gain is metered on the
    crop's ``radiance``, as :func:`render.to_photo` would. Elsewhere the photo is taken to be the
    crop's material throughout: :func:`metering_samples` (``1 / stride²`` of the crop's pixels,
    each with its own normal, roughness and albedo, in a shuffled order) laid over the whole photo
    and rendered under the photo's scene (``scenes.photo``). Shuffling makes what lies under the
    flash a fair sample of the crop: stretching the crop once over the photo instead puts the
    same corner of the crop under every photo's flash. Measured against metering a full render
    of the photo (the crop tiled ``k × k``; ``benchmarks/bench_placement.py metering``), the
    shuffled stand-in at stride 2 is as close as that reference is to itself with the tiling
    shifted by half a crop. Costs ``1 / stride²`` of the crop's render.

    Shape: ``svbrdf`` ``(B, 10, H, W)``, ``radiance`` ``(B, 3, H, W)`` the crop rendered under
    ``scenes.tile``; returns ``(B,)`` gains in ``[1 / MAX_HIGHLIGHT_DARKENING, 1]``.
    """
    if params.clip_budget is None:
        return torch.ones(svbrdf.shape[0], device=svbrdf.device)
    gain = torch.empty(svbrdf.shape[0], device=svbrdf.device)
    tiled = (scenes.scale > 1).to(svbrdf.device)
    for mask in (~tiled, tiled):
        if not bool(mask.any()):
            continue
        idx = mask.nonzero().flatten()
        if mask is tiled:
            metered = _render.render(metering_samples(svbrdf[idx], stride), scenes.photo.select(idx))
        else:
            metered = radiance[idx]
        gain[idx] = _render.highlight_gain(metered, params.clip_budget[idx], exposure=params.exposure[idx],
                                           white_balance=params.white_balance[idx], sample=mask is tiled)
    return gain


# ---------------------------------------------------------------------------- datasets


def _item_generator(seed: int | None, *keys: int) -> torch.Generator:
    """A generator for one item: from ``(seed, keys)`` when seeded, else from the global RNG
    (which the DataLoader seeds per worker from the main process's RNG)."""
    if seed is None:
        value = int(torch.randint(0, 2**62, (1,)))
    else:
        entropy = [int(k) % 2**63 for k in (seed, *keys)]
        value = int(np.random.SeedSequence(entropy).generate_state(1, dtype=np.uint64)[0] >> 2)
    return torch.Generator().manual_seed(value)


def _check_mode(image: str) -> None:
    if image not in _IMAGE_MODES:
        raise ValueError(f"unknown image mode {image!r}; valid: {', '.join(_IMAGE_MODES)}")


def _to_chw(array: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(np.moveaxis(array, -1, 0))).to(dtype)


class MaterialDataset(Dataset):
    """Ground-truth materials (strips, material folders) as random training crops.

    Args:
        materials: loaded materials (see :func:`materials.load_materials` or :meth:`from_paths`).
        crop_size: side S of the items.
        image: ``render`` (photo rendered per item on the CPU), ``stored`` (the material's own
            photo, e.g. a 5-tile strip's render; materials without one are skipped with a
            warning) or ``none`` (maps only).
        scale_range: window side / S, log-uniform (1, 1 = plain crops as the paper's 288 -> 256).
        flips, rotations: random flips / quarter turns.
        natural_fraction: share of natural-light renders (``image="render"``).
        seed: None = random every time (seeded per worker by the DataLoader); an int = item
            ``i`` is always the same crop and photo (for validation).
        samples_per_epoch: ``len()``; item ``i`` uses material ``i % len(materials)``.
        storage_dtype: dtype the maps are kept in (float16 halves the memory of big sets).

    Attributes:
        skipped: messages about materials that were left out.
    """

    def __init__(
        self,
        materials: Sequence[MaterialSample],
        *,
        crop_size: int = 256,
        image: ImageMode = "render",
        scale_range: tuple[float, float] = (1.0, 1.0),
        flips: bool = True,
        rotations: bool = True,
        natural_fraction: float = 0.0,
        seed: int | None = None,
        samples_per_epoch: int | None = None,
        storage_dtype: torch.dtype = torch.float16,
        render_options: dict | None = None,
        skipped: Sequence[str] = (),
    ) -> None:
        _check_mode(image)
        self.skipped = list(skipped)
        usable = []
        for material in materials:
            if image == "stored" and material.image is None:
                message = f"{material.source or material.name}: has no stored photo (image='stored')"
                self.skipped.append(message)
                warnings.warn(f"skipped {message}", stacklevel=2)
                continue
            usable.append(material)
        if not usable:
            raise DatasetError("no usable material for the dataset" + (f" ({len(self.skipped)} skipped)"
                                                                       if self.skipped else ""))
        self.names = [m.name for m in usable]
        self.maps = [_to_chw(m.stacked(), storage_dtype) for m in usable]
        self.images = [None if m.image is None else _to_chw(m.image, storage_dtype) for m in usable]
        self.crop_size = crop_size
        self.image = image
        self.scale_range = scale_range
        self.flips = flips
        self.rotations = rotations
        self.natural_fraction = natural_fraction
        self.seed = seed
        self.samples_per_epoch = samples_per_epoch
        self.render_options = dict(render_options or {})

    @classmethod
    def from_paths(
        cls,
        paths: str | Path | Iterable[str | Path],
        *,
        names: Iterable[str] | None = None,
        max_size: int | None = None,
        on_skip: Callable[[str], None] | None = None,
        **kwargs,
    ) -> MaterialDataset:
        """Load strips / material folders (see :func:`materials.load_materials`) into a dataset."""
        materials, skipped = load_materials(paths, names=names, max_size=max_size, on_skip=on_skip)
        return cls(materials, skipped=skipped, **kwargs)

    def __len__(self) -> int:
        return self.samples_per_epoch if self.samples_per_epoch is not None else len(self.maps)

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self):
            raise IndexError(index)
        k = index % len(self.maps)
        generator = _item_generator(self.seed, index)
        stored = self.images[k] if self.image == "stored" else None
        svbrdf, photo = augment(
            self.maps[k].float(),
            None if stored is None else stored.float(),
            crop_size=self.crop_size,
            generator=generator,
            scale_range=self.scale_range,
            flips=self.flips,
            rotations=self.rotations,
        )
        item = {"svbrdf": svbrdf, "name": self.names[k]}
        if self.image == "render":
            with torch.no_grad():
                photo = render_inputs(svbrdf[None], generator=generator, natural_fraction=self.natural_fraction,
                                      **self.render_options)[0]
        if photo is not None:
            item["image"] = photo
        return item


class ProceduralDataset(IterableDataset):
    """An endless stream of procedural materials (:func:`procedural.generate_material`).

    Material seeds are ``seed + j`` for ``j = 0, 1, 2, ...`` (or ``seed + j % pool_size`` with a
    finite pool), dealt round-robin to the DataLoader workers and distributed ranks, so that no two
    workers make the same material and a seed reproduces the stream for a given number of
    workers and ranks.

    Args:
        size: side at which materials are generated (crops of ``crop_size`` are taken from it).
        crop_size: side S of the items.
        seed: base seed; None draws one from the global RNG (a different stream each run).
        families: restrict to these procedural families (None = all, the generator picks).
        pool_size: None = a new material every item; N = cycle over N materials, cached in
            memory once made (each worker keeps its share).
        cache_dir: also keep made materials as ``.npz`` files there (shared between workers
            and runs; written atomically).
        image, scale_range, flips, rotations, natural_fraction: as :class:`MaterialDataset`.
        rank, world_size: this process's share in distributed training.
    """

    def __init__(
        self,
        *,
        size: int = 288,
        crop_size: int = 256,
        seed: int | None = 0,
        families: Sequence[str] | None = None,
        pool_size: int | None = None,
        cache_dir: str | Path | None = None,
        image: ImageMode = "render",
        scale_range: tuple[float, float] = (1.0, 1.0),
        flips: bool = True,
        rotations: bool = True,
        natural_fraction: float = 0.0,
        rank: int = 0,
        world_size: int = 1,
        render_options: dict | None = None,
    ) -> None:
        _check_mode(image)
        if image == "stored":
            raise ValueError("procedural materials have no stored photo; use image='render' or 'none'")
        if crop_size > size:
            raise ValueError(f"crop_size {crop_size} exceeds the generated size {size}")
        if pool_size is not None and pool_size < 1:
            raise ValueError(f"pool_size must be >= 1, got {pool_size}")
        from . import procedural

        if families is not None:
            unknown = [f for f in families if f not in procedural.FAMILIES]
            if unknown:
                raise ValueError(
                    f"unknown procedural famil{'ies' if len(unknown) > 1 else 'y'} {', '.join(unknown)}; "
                    f"valid: {', '.join(procedural.FAMILIES)}"
                )
        self.size = size
        self.crop_size = crop_size
        self.seed = seed
        self.families = None if families is None else list(families)
        self.pool_size = pool_size
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.image = image
        self.scale_range = scale_range
        self.flips = flips
        self.rotations = rotations
        self.natural_fraction = natural_fraction
        self.rank = rank
        self.world_size = world_size
        self.render_options = dict(render_options or {})
        self._cache: dict[int, torch.Tensor] = {}

    def material(self, material_seed: int) -> torch.Tensor:
        """The ``(10, size, size)`` float32 maps of one material seed (cached when pooled)."""
        if material_seed in self._cache:
            return self._cache[material_seed]
        maps = self._load_cached(material_seed)
        if maps is None:
            from . import procedural

            family = None
            if self.families is not None:
                family = self.families[material_seed % len(self.families)]
            material = procedural.generate_material(material_seed, self.size, family=family)
            maps = procedural.to_svbrdf_tensor(material).float()
            self._store_cached(material_seed, maps)
        if self.pool_size is not None:
            self._cache[material_seed] = maps
        return maps

    def _cache_path(self, material_seed: int) -> Path | None:
        if self.cache_dir is None:
            return None
        families = "all" if self.families is None else "-".join(self.families)
        return self.cache_dir / f"procedural_{material_seed}_{self.size}_{families}.npz"

    def _load_cached(self, material_seed: int) -> torch.Tensor | None:
        path = self._cache_path(material_seed)
        if path is None or not path.is_file():
            return None
        try:
            with np.load(path) as data:
                return torch.from_numpy(data["svbrdf"].astype(np.float32))
        except (OSError, KeyError, ValueError):
            return None  # a damaged cache file is simply remade

    def _store_cached(self, material_seed: int, maps: torch.Tensor) -> None:
        path = self._cache_path(material_seed)
        if path is None:
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
        np.savez(tmp, svbrdf=maps.numpy().astype(np.float16))
        os.replace(tmp, path)

    def __iter__(self) -> Iterator[dict]:
        info = get_worker_info()
        worker, workers = (0, 1) if info is None else (info.id, info.num_workers)
        shard = self.rank * workers + worker
        shards = self.world_size * workers
        base = self.seed if self.seed is not None else int(torch.randint(0, 2**31, (1,)))
        generator = _item_generator(base, 1_000_003, shard, shards)
        j = shard
        while True:
            offset = j if self.pool_size is None else j % self.pool_size
            material_seed = base + offset
            svbrdf, _ = augment(
                self.material(material_seed),
                crop_size=self.crop_size,
                generator=generator,
                scale_range=self.scale_range,
                flips=self.flips,
                rotations=self.rotations,
            )
            item = {"svbrdf": svbrdf, "name": f"procedural_{material_seed}"}
            if self.image == "render":
                with torch.no_grad():
                    item["image"] = render_inputs(svbrdf[None], generator=generator,
                                                  natural_fraction=self.natural_fraction,
                                                  **self.render_options)[0]
            yield item
            j += shards


def list_images(folder: str | Path, *, recursive: bool = True) -> list[Path]:
    """Image files in ``folder`` (and its sub-folders), sorted; a single file is returned as is."""
    folder = Path(folder)
    if folder.is_file():
        return [folder]
    if not folder.is_dir():
        raise DatasetError(f"{folder}: no such folder")
    pattern = "**/*" if recursive else "*"
    return sorted(p for p in folder.glob(pattern)
                  if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith("."))


class RealPhotoDataset(Dataset):
    """Real photos without ground truth (the unlabeled adversarial stream), every image in a folder.

    Each photo is read once (:func:`io.read_image`: EXIF orientation, colour space to sRGB),
    sRGB-encoded, resized so that its shorter side is ``resize_to`` (default: ``crop_size``,
    i.e. the whole photo at the training scale) and kept in memory; items are random square
    crops of ``crop_size`` with random flips and quarter turns.

    Args:
        folders: folder(s) or file(s); folders are searched recursively.
        crop_size: side S of the items.
        resize_to: shorter side after loading (None = ``crop_size``).
        seed: as :class:`MaterialDataset`.
        samples_per_epoch: ``len()`` (default: the number of photos).
        on_skip: called with a message per unreadable file (default ``warnings.warn``).

    Attributes:
        skipped: messages about files left out.
    """

    def __init__(
        self,
        folders: str | Path | Iterable[str | Path],
        *,
        crop_size: int = 256,
        resize_to: int | None = None,
        flips: bool = True,
        rotations: bool = True,
        seed: int | None = None,
        samples_per_epoch: int | None = None,
        on_skip: Callable[[str], None] | None = None,
    ) -> None:
        from .. import io as sio
        from ..colorspace import linear_to_srgb

        if isinstance(folders, (str, Path)):
            folders = [folders]
        report = on_skip or (lambda message: warnings.warn(message, stacklevel=3))
        resize_to = crop_size if resize_to is None else resize_to
        if resize_to < crop_size:
            raise ValueError(f"resize_to {resize_to} is smaller than crop_size {crop_size}")
        self.skipped: list[str] = []
        self.names: list[str] = []
        self.images: list[torch.Tensor] = []
        files: list[Path] = []
        for folder in folders:
            try:
                files += list_images(folder)
            except DatasetError as exc:
                self.skipped.append(str(exc))
                report(f"skipped {exc}")
        for path in files:
            try:
                linear = sio.read_image(path)
            except SurfaceNetError as exc:
                self.skipped.append(str(exc))
                report(f"skipped {exc}")
                continue
            srgb = torch.from_numpy(np.clip(linear_to_srgb(np.asarray(linear, dtype=np.float32)), 0.0, 1.0))
            srgb = srgb.permute(2, 0, 1).float()
            h, w = srgb.shape[-2:]
            scale = resize_to / min(h, w)
            size = (max(crop_size, round(h * scale)), max(crop_size, round(w * scale)))
            if size != (h, w):
                srgb = F.interpolate(srgb[None], size=size, mode="bilinear", align_corners=False,
                                     antialias=scale < 1)[0].clamp(0.0, 1.0)
            self.images.append(srgb.to(torch.float16))
            self.names.append(path.stem)
        if not self.images:
            where = ", ".join(str(f) for f in folders)
            raise DatasetError(f"{where}: no readable photo" + (f" ({len(self.skipped)} skipped)" if self.skipped else ""))
        self.crop_size = crop_size
        self.flips = flips
        self.rotations = rotations
        self.seed = seed
        self.samples_per_epoch = samples_per_epoch

    def __len__(self) -> int:
        return self.samples_per_epoch if self.samples_per_epoch is not None else len(self.images)

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self):
            raise IndexError(index)
        k = index % len(self.images)
        generator = _item_generator(self.seed, index)
        image = self.images[k]
        h, w = image.shape[-2:]
        top = int(torch.randint(0, h - self.crop_size + 1, (1,), generator=generator))
        left = int(torch.randint(0, w - self.crop_size + 1, (1,), generator=generator))
        crop = image[:, top : top + self.crop_size, left : left + self.crop_size].float()
        geometry = random_geometry(generator, flips=self.flips, rotations=self.rotations)
        return {"image": apply_geometry(crop, geometry, svbrdf=False), "name": self.names[k]}
