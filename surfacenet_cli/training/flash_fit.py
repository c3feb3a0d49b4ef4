"""Fit a phone flash to a photo of known maps: where the light was, and how well the maps explain
the photo (self-consistency).

A real flash photo has no ground truth, but maps that describe it must re-render it under the
flash that took it. That flash is unknown, so it is fitted: a point light co-located with the
camera at ``(x, y, z)`` above the surface (image units: the long side spans ``[-1, 1]``, x
right, y up, as :func:`.render.surface_points`), and a per-channel linear gain (exposure,
white balance and flash power in one) solved in closed form for every candidate position. The
search is a coarse grid over positions and heights followed by a few Adam steps on the best.

The residual of the best fit, as RMSE of sRGB-encoded values in [0, 1], is the photo's
self-consistency under those maps (``scripts/real_photos.py`` reports it next to the trivial
baseline's, whose maps are the photo as diffuse, flat normals, roughness 0.5, specular 0.04).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..conventions import CHANNEL_SLICES
from ..rendering.photo import linear_to_srgb
from ..rendering.render import render
from ..rendering.scenes import Scene, camera_distance, flash_scene
from .materials import downscale_maps

__all__ = ["FlashFit", "fit_flash", "trivial_maps", "downsample_maps"]

#: Pixels at or above this linear value in any channel count as clipped and are left out of the
#: gain's least squares (their true value is unknown); the sRGB residual still covers them.
CLIP_LEVEL = 0.98

#: Fields of view (degrees, across the long side) whose camera heights the grid search tries:
#: a macro-like 35°, the des19 renders' ~45°, a phone's main camera ~65°.
GRID_FOV_DEG: tuple[float, ...] = (35.0, 48.0, 65.0)

#: Flash positions the grid search tries along x and y (image units).
GRID_XY: tuple[float, ...] = (-1.2, -0.8, -0.4, 0.0, 0.4, 0.8, 1.2)


@dataclass(frozen=True)
class FlashFit:
    """The fitted flash and how well the maps re-render the photo under it.

    Attributes:
        position: ``(x, y, z)`` of the flash (and camera), image units (long side = 2).
        gain: linear RGB gain applied to the render.
        rmse: RMSE of the sRGB-encoded re-render against the photo, both clipped to [0, 1].
        size: ``(H, W)`` at which the fit was computed.
    """

    position: tuple[float, float, float]
    gain: tuple[float, float, float]
    rmse: float
    size: tuple[int, int]


def _box_factor(shape: tuple[int, ...], longest: int) -> int:
    """The whole box-filter factor that brings ``shape``'s long side to at most ``longest``."""
    return max(1, math.ceil(max(shape[:2]) / longest))


def _box(image: np.ndarray, factor: int) -> np.ndarray:
    """``(H, W, C)`` box-filtered by ``factor`` (:func:`.materials.downscale_maps`, no renormalising)."""
    return downscale_maps({"values": np.asarray(image, dtype=np.float32)}, factor)["values"]


def downsample_maps(maps: np.ndarray, longest: int) -> np.ndarray:
    """``(H, W, 10)`` stacked maps box-filtered by a whole factor to at most ``longest`` pixels on
    the long side, normals renormalised.

    The normals a box filter averages away would have spread the specular lobe: the roughness
    grows by Toksvig's estimate of their spread (the averaged normal's length ``L`` gives a slope
    variance ``(1 - L) / L``, added to GGX's ``alpha² = roughness⁴``), so the smaller maps render
    about as the mean of the larger ones does instead of with a sharp false highlight.
    """
    out = _box(maps, _box_factor(maps.shape, longest)).astype(np.float64)
    sl, rl = CHANNEL_SLICES["normal"], CHANNEL_SLICES["roughness"]
    n = out[..., sl]
    length = np.linalg.norm(n, axis=-1, keepdims=True).clip(1e-12, 1.0)
    out[..., sl] = n / length
    spread = (1.0 - length) / length
    out[..., rl] = np.clip(out[..., rl] ** 4 + spread, 0.0, 1.0) ** 0.25
    return out.astype(np.float32)


def trivial_maps(photo_linear: np.ndarray) -> np.ndarray:
    """The trivial baseline's ``(H, W, 10)`` maps for a photo: the photo (clipped to [0, 1]) as
    diffuse, flat normals, roughness 0.5, specular 0.04."""
    h, w = photo_linear.shape[:2]
    out = np.empty((h, w, 10), dtype=np.float32)
    out[..., CHANNEL_SLICES["diffuse"]] = np.clip(photo_linear, 0.0, 1.0)
    out[..., CHANNEL_SLICES["normal"]] = (0.0, 0.0, 1.0)
    out[..., CHANNEL_SLICES["roughness"]] = 0.5
    out[..., CHANNEL_SLICES["specular"]] = 0.04
    return out


def _brightest_spot(photo: np.ndarray) -> tuple[float, float]:
    """Image-unit ``(x, y)`` of the centroid of the brightest 1 % of a blurred ``(H, W, 3)`` photo."""
    h, w = photo.shape[:2]
    k = max(1, min(h, w) // 16)
    luma = torch.from_numpy(np.ascontiguousarray(photo.mean(axis=2), dtype=np.float32))[None, None]
    # A box blur (edges replicated): highlights are found, specks are not.
    blur = F.avg_pool2d(F.pad(luma, (k, k, k, k), mode="replicate"), 2 * k + 1, stride=1)[0, 0].numpy()
    rows, cols = np.nonzero(blur >= np.quantile(blur, 0.99))
    pitch = 2.0 / max(h, w)
    return float((cols.mean() - (w - 1) / 2) * pitch), float(-(rows.mean() - (h - 1) / 2) * pitch)


def _scenes(position: torch.Tensor) -> Scene:
    """Unit-intensity point flashes co-located with cameras at ``position`` ``(B, 3)`` (height z)."""
    fov = torch.rad2deg(2 * torch.atan(1 / position[:, 2]))
    return flash_scene(position.shape[0], camera_xy=position[:, :2], fov_deg=fov, intensity=1.0)


def _residual(maps: torch.Tensor, photo: torch.Tensor, position: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """sRGB RMSE ``(B,)`` and gains ``(B, 3)`` of the maps ``(1, 10, H, W)`` rendered under each
    flash of ``position`` ``(B, 3)`` against the linear photo ``(1, 3, H, W)``."""
    b = position.shape[0]
    radiance = render(maps.expand(b, -1, -1, -1), _scenes(position))
    valid = (photo < CLIP_LEVEL).all(dim=1, keepdim=True).to(radiance.dtype)
    gain = (valid * radiance * photo).sum((2, 3)) / (valid * radiance * radiance).sum((2, 3)).clamp_min(1e-12)
    fitted = (radiance * gain[:, :, None, None]).clamp(0.0, 1.0)
    err = linear_to_srgb(fitted) - linear_to_srgb(photo.clamp(0.0, 1.0))
    return err.pow(2).mean((1, 2, 3)).sqrt(), gain


def fit_flash(photo_linear: np.ndarray, maps: np.ndarray, *, longest: int = 256, refine_steps: int = 60) -> FlashFit:
    """The co-located flash under which ``maps`` best re-render ``photo_linear``.

    Args:
        photo_linear: ``(H, W, 3)`` float, linear sRGB (as :func:`surfacenet_cli.io.read_image`).
        maps: ``(H, W, 10)`` stacked maps of the same photo (conventions' order), the same size.
        longest: both are box-filtered to at most this many pixels on the long side first.
        refine_steps: Adam steps after the grid search (0: grid only).

    Returns:
        The :class:`FlashFit`. Raises ``ValueError`` for mismatched or malformed inputs.
    """
    photo_linear = np.asarray(photo_linear)
    maps = np.asarray(maps)
    if photo_linear.ndim != 3 or photo_linear.shape[2] != 3:
        raise ValueError(f"photo must be (H, W, 3), got {photo_linear.shape}")
    if maps.shape != (*photo_linear.shape[:2], 10):
        raise ValueError(f"maps must be (H, W, 10) like the photo {photo_linear.shape[:2]}, got {maps.shape}")
    photo_small = _box(photo_linear, _box_factor(photo_linear.shape, longest))
    maps_small = downsample_maps(maps, longest)
    photo_t = torch.from_numpy(np.ascontiguousarray(photo_small.transpose(2, 0, 1)))[None]
    maps_t = torch.from_numpy(np.ascontiguousarray(maps_small.transpose(2, 0, 1)))[None]
    h, w = photo_small.shape[:2]
    half_w, half_h = (w / max(h, w)), (h / max(h, w))
    heights = [float(camera_distance(f)) for f in GRID_FOV_DEG]
    bright_x, bright_y = _brightest_spot(photo_small)
    candidates = [[x * half_w, y * half_h, z] for z in heights for y in GRID_XY for x in GRID_XY]
    # A co-located flash's highlight on a flat surface lies right below it: sharp specular lobes
    # make the grid's residual jagged, and this candidate starts the search on the highlight.
    candidates += [[bright_x + dx, bright_y + dy, z] for z in heights for dx in (-0.1, 0.0, 0.1) for dy in (-0.1, 0.0, 0.1)]
    with torch.no_grad():
        grid = torch.tensor(candidates, dtype=torch.float32)
        rmse = torch.cat([_residual(maps_t, photo_t, chunk)[0] for chunk in grid.split(49)])
    best = grid[int(torch.argmin(rmse))].clone()
    # Refine x, y and log z; the gain stays in closed form inside the residual.
    params = torch.tensor([float(best[0]), float(best[1]), math.log(float(best[2]))], requires_grad=True)
    optimiser = torch.optim.Adam([params], lr=0.02)
    best_rmse = float(rmse.min())
    best_params = params.detach().clone()
    for _ in range(refine_steps):
        position = torch.stack([params[0], params[1], params[2].exp()])[None]
        loss, _ = _residual(maps_t, photo_t, position)
        if float(loss.detach()) < best_rmse:
            best_rmse, best_params = float(loss.detach()), params.detach().clone()
        optimiser.zero_grad()
        loss.sum().backward()
        optimiser.step()
    with torch.no_grad():
        position = torch.stack([best_params[0], best_params[1], best_params[2].exp()])[None]
        final, gain = _residual(maps_t, photo_t, position)
    return FlashFit(
        position=tuple(float(v) for v in position[0]),
        gain=tuple(float(v) for v in gain[0]),
        rmse=float(final[0]),
        size=(h, w),
    )
