"""Photo sets rendered from known maps: what the fit is tested and evaluated on.

:func:`draw_poses` draws where a user holds the phone over a material window (patch units: the
window spans ``[-1, 1]²``; see :mod:`surfacenet_cli.rendering.scenes`); :func:`shoot_rectified`
renders photos already rectified to the window (the ``cameras.json`` path of ``capture-set``) with
the camera pipeline of training (exposure, sensor noise, 8-bit sRGB; :func:`~surfacenet_cli.
rendering.photo.to_photo`). The marker-sheet path's perspective photos are in
:mod:`surfacenet_cli.fitting.sheet_photos`.

Poses (defaults): the camera ``height`` above the window is uniform in ``HEIGHT_RANGE`` half-widths
(a 10 cm window from 25-40 cm), its foot point within ``tilt`` of the height from the centre
(``tan`` of the view angle), the flash ``flash_offset`` from the lens in a random direction (phones
put it 0.5-1.5 cm beside the lens: 0.1-0.3 half-widths of a 10 cm window). The first pose of a set
is the most frontal one (tilt up to a quarter of the others').
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..rendering.photo import srgb_to_linear, to_photo
from ..rendering.render import render
from .observations import Observations, flash_scenes

__all__ = ["HEIGHT_RANGE", "Poses", "draw_poses", "shoot_rectified", "observations_from_photos"]

HEIGHT_RANGE = (5.0, 8.0)


@dataclass(frozen=True)
class Poses:
    """Cameras and flashes of a set, ``(K, 3)`` each, patch units."""

    cameras: torch.Tensor
    lights: torch.Tensor

    @property
    def count(self) -> int:
        return self.cameras.shape[0]

    def select(self, index: list[int]) -> Poses:
        idx = torch.as_tensor(index, dtype=torch.long)
        return Poses(self.cameras[idx], self.lights[idx])


def draw_poses(count: int, *, generator: torch.Generator, tilt: float = 0.45, flash_offset: float = 0.2,
               height_range: tuple[float, float] = HEIGHT_RANGE, frontal_first: bool = True) -> Poses:
    """``count`` phone poses over the window (see the module docstring)."""
    h = height_range[0] + (height_range[1] - height_range[0]) * torch.rand(count, generator=generator)
    radius = tilt * torch.sqrt(torch.rand(count, generator=generator))
    if frontal_first:
        radius[0] = radius[0] * 0.25
    angle = 2 * math.pi * torch.rand(count, generator=generator)
    cams = torch.stack([h * radius * torch.cos(angle), h * radius * torch.sin(angle), h], 1)
    side = 2 * math.pi * torch.rand(count, generator=generator)
    offset = torch.stack([flash_offset * torch.cos(side), flash_offset * torch.sin(side), torch.zeros(count)], 1)
    return Poses(cams, cams + offset)


def shoot_rectified(maps: torch.Tensor, poses: Poses, *, intensity: float | None = None, exposure_jitter: float = 0.0,
                    noise_std: float = 0.004, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Rectified flash photos of ``maps``: ``(K, 3, H, W)`` sRGB in [0, 1] (8-bit codes) and the ``(K,)`` gains used.

    ``intensity``: the flash's radiant intensity (patch units); ``None`` puts the white Lambertian
    level under the first camera at 0.9 (a phone metering for a mid-grey material). Each photo's
    exposure is that times ``exp(N(0, exposure_jitter))`` (0: exposure locked).
    """
    k = poses.count
    if intensity is None:
        intensity = 0.9 * math.pi * float(poses.lights[0, 2]) ** 2
    jitter = torch.exp(exposure_jitter * torch.randn(k, generator=generator))
    gains = intensity * jitter
    with torch.no_grad():
        rad = render(maps.expand(k, -1, -1, -1), flash_scenes(poses.cameras, poses.lights))
        photos = to_photo(rad, exposure=gains, noise_std=noise_std, generator=generator)
    return photos, gains


def observations_from_photos(photos_srgb: torch.Tensor, poses: Poses, *, clip_level: float = 0.99) -> Observations:
    """:class:`Observations` of rectified sRGB photos: linearised, clipped pixels (any channel at or above
    ``clip_level`` in sRGB) left out."""
    valid = (photos_srgb.amax(1, keepdim=True) < clip_level).float()
    return Observations(srgb_to_linear(photos_srgb), valid, poses.cameras.float(), poses.lights.float())
