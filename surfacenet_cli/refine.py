"""``capture --refine``: the network's maps of one flash photo, refined against that photo (torch, ``[fit]``).

The photo is taken as a view straight down on a flat surface (capture's assumption): pixel
``(i, j)`` is the patch point under it (:mod:`surfacenet_cli.rendering.scenes`, patch units with
the photo's long side spanning ``[-1, 1]``). The flash is where capture's flash estimate puts it
(:func:`surfacenet_cli.light.estimate_flash`: foot point and height in photo pixels), and the
camera is taken at the flash (a phone's flash is within a centimetre of its lens).

What one photo may change, and why (measured in ``docs/capture-set.md``): one photo under one
light cannot tell a bump from a shade of albedo, nor a glossy specular from a rough one away from
the highlight; the refinement that lets every map move explains the photo with wrong maps. So
:func:`surfacenet_cli.fitting.settings.settings_for` ``(1)`` lets the diffuse albedo change per
pixel (its level and detail follow the photo), leaves the normals at the network's, and lets the
roughness and specular change only as a smooth field of a few cells (their level, e.g. near the
highlight), held to the network's by a prior. Clipped pixels are left out.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .conventions import CHANNEL_SLICES, MAP_NAMES
from .errors import InputError
from .light import FlashEstimate, estimate_flash
from .photoset import clipped_mask

__all__ = ["MIN_FLASH_CONFIDENCE", "RefineResult", "flash_for_refine", "sheet_in_photo", "refine_maps"]

#: A flash estimate less confident than this does not count as a flash (``light.estimate_flash``).
MIN_FLASH_CONFIDENCE = 0.5


@dataclass(frozen=True)
class RefineResult:
    """A refined capture.

    Attributes:
        maps: ``{map: (H, W, C) float32}`` the four model maps, refined.
        flash: the flash used.
        rmse_start, rmse: the photo's re-render RMSE (sRGB) with the network's maps (best gain) and
            with the refined maps.
        iterations, seconds: the fit's steps and wall time.
    """

    maps: dict[str, np.ndarray]
    flash: FlashEstimate
    rmse_start: float
    rmse: float
    iterations: int
    seconds: float


def flash_for_refine(image: np.ndarray, source: str) -> FlashEstimate:
    """The photo's flash, or an :class:`InputError` saying that ``--refine`` needs a flash photo."""
    flash = estimate_flash(image, min_confidence=MIN_FLASH_CONFIDENCE)
    if flash is None:
        raise InputError(f"{source}: no flash found in this photo; --refine needs a photo taken with the flash on "
                         "(capture it without --refine)")
    return flash


def sheet_in_photo(image: np.ndarray) -> bool:
    """Whether the photo shows the default marker sheet (at least :data:`markers.MIN_MARKERS` of its markers);
    False without OpenCV."""
    from . import markers
    from .errors import ToolMissingError

    try:
        markers.require_cv2()
    except ToolMissingError:
        return False
    found, _ = markers.detect_markers(image, markers.default_sheet())
    return len(found) >= markers.MIN_MARKERS


def refine_maps(image: np.ndarray, maps: dict[str, np.ndarray], flash: FlashEstimate, *,
                progress: Callable[[int, int, float], None] | None = None) -> RefineResult:
    """Refine ``maps`` against the photo ``image``.

    Args:
        image: ``(H, W, 3)`` float32 linear photo (``io.read_image``).
        maps: the network's four maps at the photo's size, ``{map: (H, W, C)}``.
        flash: where the flash is (photo pixels, :class:`~surfacenet_cli.light.FlashEstimate`).
        progress: the fit's ``(done, total, loss)``.
    """
    from .capture_set import require_fit

    fit_mod, observations, settings_mod = require_fit()
    import torch

    h, w = image.shape[:2]
    missing = [m for m in MAP_NAMES if m not in maps]
    if missing:
        raise ValueError(f"refine_maps needs all four model maps; missing {', '.join(missing)}")
    pitch = 2.0 / max(h, w)
    light = torch.tensor([[(flash.x - w / 2) * pitch, -(flash.y - h / 2) * pitch, flash.height * pitch]])
    photo = torch.from_numpy(np.ascontiguousarray(np.moveaxis(image, -1, 0)))[None].float()
    valid = torch.from_numpy((~clipped_mask(image))[None, None].astype(np.float32))
    obs = observations.Observations(photo, valid, light.clone(), light.clone())
    start = torch.from_numpy(np.ascontiguousarray(np.moveaxis(
        np.concatenate([np.asarray(maps[m], np.float32) for m in MAP_NAMES], -1), -1, 0)))[None]
    result = fit_mod.fit_maps(obs, start, settings_mod.settings_for(1), progress=progress)
    arr = np.ascontiguousarray(np.moveaxis(result.maps[0].numpy(), 0, -1))
    out = {m: np.ascontiguousarray(arr[..., CHANNEL_SLICES[m]]) for m in MAP_NAMES}
    return RefineResult(out, flash, result.rmse_start[0], result.rmse_fit[0], result.iterations, result.seconds)
