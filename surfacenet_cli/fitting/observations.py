"""What the fit sees: photos of one flat material, where each pixel is valid, and the lights.

Geometry is in the renderer's patch units (:mod:`surfacenet_cli.rendering.scenes`): the material
window spans ``[-1, 1]²`` at ``z = 0``, x right, y up (image row 0 is ``y = +1``), z towards the
camera. Every photo is rectified to the window: pixel ``(i, j)`` of each photo shows the same
texel as pixel ``(i, j)`` of the maps, so a photo differs from another only by where its camera
and its flash were.

A photo's linear value is modelled as ``gain_k · radiance_k`` with ``radiance_k`` the renderer's
output for a flash of unit intensity at ``lights[k]`` seen from ``cameras[k]``; the gain holds
the flash's power and the photo's exposure (:mod:`.fit` splits it in two).

Paper samples (optional) are points of known albedo outside the window (the marker sheet's white
paper): they fix the gains absolutely, so the diffuse level is calibrated.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F

from ..rendering.scenes import Scene

__all__ = ["PaperSamples", "Observations", "flash_scenes", "downsample_observations"]


@dataclass(frozen=True)
class PaperSamples:
    """Points of white paper seen by every photo.

    Attributes:
        points: ``(2, 1, M)`` float32 ``(x, y)`` of the samples in patch units (outside the window).
        values: ``(K, 3, 1, M)`` float32 linear photo values there.
        valid: ``(K, 1, 1, M)`` float32 1 where the sample is usable (seen, not clipped, not on a
            marker), else 0.
        albedo: the paper's Lambertian albedo (one value, linear).
    """

    points: torch.Tensor
    values: torch.Tensor
    valid: torch.Tensor
    albedo: float


@dataclass(frozen=True)
class Observations:
    """Rectified photos of one material and where their cameras and flashes were.

    Attributes:
        photos: ``(K, 3, H, W)`` float32 linear photo values (what ``io.read_image`` gives,
            rectified to the window), ``[0, 1]``.
        valid: ``(K, 1, H, W)`` float32 1 where a pixel is usable (inside the photo, not clipped,
            photo not left out), else 0.
        cameras: ``(K, 3)`` float32 camera centres, patch units.
        lights: ``(K, 3)`` float32 flash positions, patch units.
        paper: white-paper samples (exposure reference) or ``None``.
    """

    photos: torch.Tensor
    valid: torch.Tensor
    cameras: torch.Tensor
    lights: torch.Tensor
    paper: PaperSamples | None = None

    def __post_init__(self) -> None:
        k = self.photos.shape[0]
        if self.photos.dim() != 4 or self.photos.shape[1] != 3:
            raise ValueError(f"photos must be (K, 3, H, W), got {tuple(self.photos.shape)}")
        if self.valid.shape != (k, 1, *self.photos.shape[2:]):
            raise ValueError(f"valid must be {(k, 1, *self.photos.shape[2:])}, got {tuple(self.valid.shape)}")
        for name in ("cameras", "lights"):
            if tuple(getattr(self, name).shape) != (k, 3):
                raise ValueError(f"{name} must be ({k}, 3), got {tuple(getattr(self, name).shape)}")

    @property
    def count(self) -> int:
        return self.photos.shape[0]

    @property
    def size(self) -> tuple[int, int]:
        return self.photos.shape[2], self.photos.shape[3]

    def select(self, keep: list[int]) -> Observations:
        """The photos at ``keep`` (the paper samples too)."""
        idx = torch.as_tensor(keep, dtype=torch.long)
        paper = self.paper
        if paper is not None:
            paper = replace(paper, values=paper.values[idx], valid=paper.valid[idx])
        return Observations(self.photos[idx], self.valid[idx], self.cameras[idx], self.lights[idx], paper)


def flash_scenes(cameras: torch.Tensor, lights: torch.Tensor) -> Scene:
    """One unit-intensity isotropic point light per photo: ``(K, 3)`` cameras and lights -> a scene of batch K."""
    k = cameras.shape[0]
    axis = torch.zeros(k, 1, 3, dtype=cameras.dtype)
    axis[..., 2] = -1.0
    empty = torch.zeros(k, 0, 3, dtype=cameras.dtype)
    return Scene(camera=cameras, light_pos=lights[:, None, :], light_intensity=torch.ones(k, 1, 3, dtype=cameras.dtype),
                 light_axis=axis, light_exponent=torch.zeros(k, 1, dtype=cameras.dtype), dir_direction=empty,
                 dir_irradiance=empty.clone())


def downsample_observations(obs: Observations, size: tuple[int, int]) -> Observations:
    """The observations at ``(h, w)``: photos area-averaged; a coarse pixel is valid only where every
    photo pixel under it is (a clipped highlight must not leak into its neighbours' average)."""
    if tuple(size) == obs.size:
        return obs
    photos = F.adaptive_avg_pool2d(obs.photos * obs.valid, size)
    cover = F.adaptive_avg_pool2d(obs.valid, size)
    valid = (cover > 0.999).float()
    photos = torch.where(valid > 0, photos / cover.clamp_min(1e-6), torch.zeros_like(photos))
    return replace(obs, photos=photos, valid=valid)
