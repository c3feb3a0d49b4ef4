"""Perspective phone photos of a material inside the printed marker sheet, rendered (tests and evaluation).

The scene: the material fills the sheet's window; the sheet's white paper (a Lambertian of
``paper_albedo``, the markers' ink 0.03) lies around it, a grey table (albedo 0.2, roughness 0.7,
F0 0.04) beyond the page. A pinhole phone camera (:func:`surfacenet_cli.markers.intrinsics`) at a
pose in the sheet frame looks at a point near the window's centre; its flash is a unit point light
at the camera plus the flash offset. Every photo pixel is supersampled ``supersample²`` times: the
ray through each sample meets the plane ``z = 0`` (ray-plane intersection), the maps are sampled
there (bilinear), and the project's renderer shades it (:func:`~surfacenet_cli.rendering.
point_light.render_point_light`, in the window's patch units). The samples are averaged and the
photo pipeline of training applied (:func:`~surfacenet_cli.rendering.photo.to_photo`: exposure,
noise, 8-bit sRGB).

Frames as :mod:`surfacenet_cli.markers` (sheet frame in mm; OpenCV camera frame; photo pixel
centres at integers).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..conventions import CHANNEL_SLICES, TOTAL_CHANNELS
from ..markers import SheetGeometry, draw_sheet, intrinsics
from ..rendering.photo import to_photo
from ..rendering.point_light import render_point_light

__all__ = ["PhoneCamera", "look_at", "draw_phone_cameras", "shoot_sheet"]

_INK_ALBEDO = 0.03
_TABLE = (0.2, 0.7, 0.04)  # albedo, roughness, F0


@dataclass(frozen=True)
class PhoneCamera:
    """A phone's pose and optics.

    Attributes:
        rotation: ``(3, 3)`` sheet -> camera frame (rows: the camera's x right, y down, z forward).
        camera_mm: ``(3,)`` its centre in the sheet frame.
        flash_offset_mm: ``(X, Y)`` the flash from the lens, X to the photo's right, Y to its top.
        width, height: photo size in pixels.
        fov_deg: field of view across the long side.
    """

    rotation: np.ndarray
    camera_mm: np.ndarray
    flash_offset_mm: tuple[float, float]
    width: int
    height: int
    fov_deg: float

    def matrix(self) -> np.ndarray:
        return intrinsics(self.width, self.height, fov_deg=self.fov_deg)

    def flash_mm(self) -> np.ndarray:
        return self.camera_mm + self.rotation.T @ np.array([self.flash_offset_mm[0], -self.flash_offset_mm[1], 0.0])


def look_at(camera_mm: np.ndarray, target_mm: np.ndarray, roll_deg: float = 0.0) -> np.ndarray:
    """``(3, 3)`` rotation of a camera at ``camera_mm`` looking at ``target_mm``, the photo's top towards the
    sheet's +y (rolled by ``roll_deg`` about the view axis)."""
    fwd = np.asarray(target_mm, float) - np.asarray(camera_mm, float)
    fwd /= np.linalg.norm(fwd)
    up = np.array([0.0, 1.0, 0.0])
    right = np.cross(fwd, up)
    if np.linalg.norm(right) < 1e-6:
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    r = math.radians(roll_deg)
    right, down = math.cos(r) * right + math.sin(r) * down, -math.sin(r) * right + math.cos(r) * down
    return np.stack([right, down, fwd])


def draw_phone_cameras(count: int, *, rng: np.random.Generator, height_mm: tuple[float, float] = (280.0, 380.0),
                       tilt: float = 0.4, width: int = 1600, height: int = 1200, fov_deg: float = 65.0,
                       flash_offset_mm: tuple[float, float] = (10.0, 0.0)) -> list[PhoneCamera]:
    """``count`` hand-held phone poses over the window: height uniform in ``height_mm``, the camera's foot within
    ``tilt`` of its height from the centre (the first one within a quarter of that: the frontal shot), aimed at
    a point within 10 mm of the window's centre, rolled by up to 10°."""
    out = []
    for i in range(count):
        h = rng.uniform(*height_mm)
        radius = tilt * h * math.sqrt(rng.uniform()) * (0.25 if i == 0 else 1.0)
        angle = rng.uniform(0, 2 * math.pi)
        cam = np.array([radius * math.cos(angle), radius * math.sin(angle), h])
        target = np.r_[rng.uniform(-10, 10, 2), 0.0]
        out.append(PhoneCamera(look_at(cam, target, rng.uniform(-10, 10)), cam, flash_offset_mm, width, height, fov_deg))
    return out


def _sheet_albedo(sheet: SheetGeometry, per_mm: float, paper_albedo: float) -> tuple[torch.Tensor, tuple[float, ...]]:
    """The page as an albedo texture ``(1, 1, H, W)`` and its extent in the sheet frame (x0, x1, y0, y1) mm."""
    dpi = per_mm * 25.4
    page = draw_sheet(sheet, dpi).astype(np.float32) / 255.0
    albedo = _INK_ALBEDO + (paper_albedo - _INK_ALBEDO) * page
    _, (w_mm, h_mm), (cx, cy) = sheet.page
    return torch.from_numpy(albedo)[None, None], (-cx, w_mm - cx, cy - h_mm, cy)


def _sample(texture: torch.Tensor, x: torch.Tensor, y: torch.Tensor, extent: tuple[float, ...]) -> torch.Tensor:
    """Bilinear samples ``(1, C, h, w)`` of ``texture`` covering ``extent`` at sheet points ``x``, ``y`` ``(h, w)``."""
    x0, x1, y0, y1 = extent
    gx = (x - x0) / (x1 - x0) * 2 - 1
    gy = (y1 - y) / (y1 - y0) * 2 - 1
    grid = torch.stack([gx, gy], -1)[None].to(texture.dtype)
    return F.grid_sample(texture, grid, mode="bilinear", padding_mode="border", align_corners=False)


def shoot_sheet(maps: torch.Tensor, sheet: SheetGeometry, camera: PhoneCamera, *, gain: float,
                paper_albedo: float = 0.85, noise_std: float = 0.004, supersample: int = 2,
                generator: torch.Generator | None = None, band_rows: int = 128) -> torch.Tensor:
    """One photo: ``(H, W, 3)`` float32 sRGB in [0, 1] (8-bit codes).

    ``maps``: ``(1, 10, N, N)`` the material in the window; ``gain``: exposure times flash intensity
    (linear photo value per unit of the renderer's radiance in the window's patch units).
    """
    if maps.dim() != 4 or maps.shape[:2] != (1, TOTAL_CHANNELS):
        raise ValueError(f"maps must be (1, {TOTAL_CHANNELS}, N, N), got {tuple(maps.shape)}")
    half = sheet.window_mm / 2
    k = camera.matrix()
    k_inv = np.linalg.inv(k)
    rot_t = camera.rotation.T
    cam = camera.camera_mm
    per_mm = max(4.0, 2.0 * maps.shape[-1] / sheet.window_mm)
    albedo, extent = _sheet_albedo(sheet, per_mm, paper_albedo)
    s = supersample
    h_out, w_out = camera.height, camera.width
    cam_t = torch.tensor(cam / half, dtype=torch.float32)[None]
    flash_t = torch.tensor(camera.flash_mm() / half, dtype=torch.float32)[None]
    radiance = torch.empty(1, 3, h_out, w_out)
    u_sub = (torch.arange(w_out * s, dtype=torch.float64) + 0.5) / s - 0.5
    for r0 in range(0, h_out, band_rows):
        r1 = min(h_out, r0 + band_rows)
        v_sub = (torch.arange(r0 * s, r1 * s, dtype=torch.float64) + 0.5) / s - 0.5
        vv, uu = torch.meshgrid(v_sub, u_sub, indexing="ij")
        rays = torch.stack([uu, vv, torch.ones_like(uu)], -1) @ torch.from_numpy(k_inv.T) @ torch.from_numpy(rot_t.T)
        lam = -cam[2] / rays[..., 2]
        x = (cam[0] + lam * rays[..., 0]).float()
        y = (cam[1] + lam * rays[..., 1]).float()
        inside = (x.abs() < half) & (y.abs() < half)
        material = _sample(maps.float(), x / half, y / half, (-1.0, 1.0, -1.0, 1.0))
        paper = _sample(albedo, x, y, extent)[0, 0]
        on_page = (x > extent[0]) & (x < extent[1]) & (y > extent[2]) & (y < extent[3])
        surround = torch.zeros(1, TOTAL_CHANNELS, *x.shape)
        diffuse = torch.where(on_page, paper, torch.full_like(paper, _TABLE[0]))
        surround[:, CHANNEL_SLICES["diffuse"]] = diffuse[None, None]
        surround[:, CHANNEL_SLICES["normal"].start + 2] = 1.0
        surround[:, CHANNEL_SLICES["roughness"]] = torch.where(on_page, 1.0, _TABLE[1])[None, None]
        surround[:, CHANNEL_SLICES["specular"]] = torch.where(on_page, 0.0, _TABLE[2])[None, None]
        per_sample = torch.where(inside[None, None], material, surround)
        points = torch.stack([x / half, y / half], 0)
        with torch.no_grad():
            rad = render_point_light(per_sample, cam_t, flash_t, points)
        radiance[:, :, r0:r1] = F.avg_pool2d(rad, s) if s > 1 else rad
    with torch.no_grad():
        photo = to_photo(radiance, exposure=gain, noise_std=noise_std, generator=generator)
    return np.ascontiguousarray(photo[0].permute(1, 2, 0).numpy())
