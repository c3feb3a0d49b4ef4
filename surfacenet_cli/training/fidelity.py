"""Fidelity of the renderer to the des19 reference flash renders (torch).

The first 256² tile of each ``des19/input/NAME.png`` strip is the dataset authors' flash rendering
of the material ``des19/gt/NAME.png`` (a 2048×512 strip [normal | diffuse | roughness | specular]).
Per image only the flash **position and intensity** are fitted; everything else is the single
global :class:`FidelityConvention` (how maps are decoded, the camera, the light model, the photo
encoding). The mean RMSE over the images (8-bit values in [0, 1]) measures how close our renderer
and conventions are to the authors'; the spread of the fitted lights is what training scenes are
randomised over (:class:`surfacenet_cli.training.scenes.FlashSpread`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import DatasetError, ImageReadError
from .photo import linear_to_srgb
from .render import render
from .scenes import FlashSpread, Scene, camera_distance

__all__ = [
    "FidelityConvention",
    "DEFAULT_CONVENTION",
    "LightFit",
    "FidelityReport",
    "decode_gt_strip",
    "encode_photo",
    "fit_light",
    "find_pairs",
    "run_fidelity",
    "spread_from_fits",
]


@dataclass(frozen=True)
class FidelityConvention:
    """The global conventions under which our renders match the authors' (see docs/readme/renderer.md).

    Attributes:
        fov_deg: camera full field of view; the camera is above the patch centre at
            ``1 / tan(fov / 2)`` (40° -> 2.75, as in Deschaintre et al.'s scenes).
        gamma: photo encoding of the clipped linear radiance: ``"2.2"`` (``x ** (1 / 2.2)``) or
            ``"srgb"``.
        diffuse_srgb, specular_srgb: decode these maps from sRGB (False: stored linear).
        flip_green: flip the normal map's Y (DirectX storage).
        cone_exponent: flash cone exponent (0 = isotropic point light).
        cone_aim: where the flash's cone points: ``"down"`` (``-z``) or ``"centre"`` (the patch centre).
        size: resolution of the comparison (maps area-averaged from 512², normals renormalised).
    """

    fov_deg: float = 2 * math.degrees(math.atan(1 / 2.75))
    gamma: str = "2.2"
    diffuse_srgb: bool = False
    specular_srgb: bool = False
    flip_green: bool = False
    cone_exponent: float = 0.0
    cone_aim: str = "down"
    size: int = 256


DEFAULT_CONVENTION = FidelityConvention()


@dataclass(frozen=True)
class LightFit:
    """One fitted image: ``light`` ``(x, y, z)`` in patch units, radiant ``intensity``, ``rmse``."""

    name: str
    rmse: float
    light: tuple[float, float, float]
    intensity: float


@dataclass(frozen=True)
class FidelityReport:
    fits: tuple[LightFit, ...]
    convention: FidelityConvention

    @property
    def mean_rmse(self) -> float:
        return float(np.mean([f.rmse for f in self.fits]))


def _read_rgb(path: Path) -> np.ndarray:
    """Stored (encoded) values of an 8/16-bit image in [0, 1], ``(H, W, 3)`` float32."""
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(str(path))
    if buf.has_error:
        raise ImageReadError(f"{path}: cannot read image ({buf.geterror().strip()})")
    pixels = buf.get_pixels(oiio.FLOAT)
    if pixels is None or pixels.ndim != 3 or pixels.shape[2] < 3:
        raise ImageReadError(f"{path}: expected an RGB image")
    return np.ascontiguousarray(pixels[..., :3], dtype=np.float32)


def _srgb_decode(x: torch.Tensor) -> torch.Tensor:
    return torch.where(x <= 0.04045, x / 12.92, ((x.clamp_min(0.04045) + 0.055) / 1.055) ** 2.4)


def decode_gt_strip(strip: torch.Tensor, convention: FidelityConvention = DEFAULT_CONVENTION) -> torch.Tensor:
    """A [normal | diffuse | roughness | specular] strip ``(3, S, 4S)`` of stored values -> ``(10, N, N)``.

    Maps are decoded with the convention and area-averaged to ``convention.size`` (normals are
    averaged as vectors and renormalised).
    """
    _, side, width = strip.shape
    if width != 4 * side:
        raise ValueError(f"a gt strip must be 4 square tiles side by side, got {width}×{side}")
    normal, diffuse, rough, spec = (strip[:, :, i * side:(i + 1) * side] for i in range(4))
    normal = normal * 2 - 1
    if convention.flip_green:
        normal = normal * torch.tensor([1.0, -1.0, 1.0])[:, None, None]
    if convention.diffuse_srgb:
        diffuse = _srgb_decode(diffuse)
    if convention.specular_srgb:
        spec = _srgb_decode(spec)
    maps = torch.cat([diffuse, normal, rough[:1], spec], 0)[None]
    if side != convention.size:
        if side % convention.size:
            maps = F.interpolate(maps, size=convention.size, mode="area")
        else:
            maps = F.avg_pool2d(maps, side // convention.size)
    maps = maps[0]
    maps[3:6] = F.normalize(maps[3:6], dim=0, eps=1e-8)
    return maps


def encode_photo(radiance: torch.Tensor, gamma: str) -> torch.Tensor:
    """Clipped linear radiance -> encoded values (differentiable, no 8-bit rounding)."""
    x = radiance.clamp(0.0, 1.0)
    if gamma == "srgb":
        return linear_to_srgb(x)
    if gamma == "2.2":
        # clamp_min keeps the gradient of x ** (1/2.2) finite at black pixels.
        return x.clamp_min(1e-6) ** (1 / 2.2)
    raise ValueError(f"unknown gamma {gamma!r}; valid: 2.2, srgb")


def _scene(params: torch.Tensor, convention: FidelityConvention) -> Scene:
    """``params`` = (x, y, z, ln I) -> a one-light scene with the camera of the convention."""
    b = params.shape[0]
    cam = torch.zeros(b, 3, dtype=params.dtype)
    cam[:, 2] = camera_distance(convention.fov_deg)
    pos = params[:, None, :3]
    if convention.cone_aim == "centre":
        axis = -pos
    elif convention.cone_aim == "down":
        axis = torch.zeros(b, 1, 3, dtype=params.dtype)
        axis[..., 2] = -1.0
    else:
        raise ValueError(f"unknown cone_aim {convention.cone_aim!r}; valid: down, centre")
    return Scene(
        camera=cam,
        light_pos=pos,
        light_intensity=torch.exp(params[:, 3:4])[:, None, :].expand(b, 1, 3),
        light_axis=axis,
        light_exponent=torch.full((b, 1), convention.cone_exponent, dtype=params.dtype),
        dir_direction=torch.zeros(b, 0, 3, dtype=params.dtype),
        dir_irradiance=torch.zeros(b, 0, 3, dtype=params.dtype),
    )


def _photo(params: torch.Tensor, svbrdf: torch.Tensor, convention: FidelityConvention) -> torch.Tensor:
    b = params.shape[0]
    return encode_photo(render(svbrdf.expand(b, -1, -1, -1), _scene(params, convention)), convention.gamma)


def fit_light(
    svbrdf: torch.Tensor,
    target: torch.Tensor,
    *,
    convention: FidelityConvention = DEFAULT_CONVENTION,
    iterations: int = 60,
) -> tuple[float, tuple[float, float, float], float]:
    """Fit one flash (position, intensity) so that our render of ``svbrdf`` matches ``target``.

    Shapes: ``svbrdf`` ``(10, N, N)`` in the conventions, ``target`` ``(3, N, N)`` encoded values.
    A coarse grid at N/4 (positions over the patch, heights, intensities) seeds Adam at N/2, then a
    few Adam steps at N refine. Returns ``(rmse of the 8-bit render, (x, y, z), intensity)``.
    """
    n = target.shape[-1]
    coarse, mid = max(n // 4, 8), max(n // 2, 8)

    def pooled(t: torch.Tensor, size: int) -> torch.Tensor:
        t = t[None]
        out = F.avg_pool2d(t, n // size) if size < n else t
        if t.shape[1] == 10:
            out = out.clone()
            out[:, 3:6] = F.normalize(out[:, 3:6], dim=1, eps=1e-8)
        return out

    cam_z = camera_distance(convention.fov_deg)
    xs = torch.linspace(-0.8, 0.8, 7)
    zs = torch.tensor([0.6, 0.8, 1.0]) * cam_z
    log_i = torch.linspace(0.5, 6.0, 8)
    grid = torch.cartesian_prod(xs, xs, zs, log_i)
    m_c, t_c = pooled(svbrdf, coarse), pooled(target, coarse)
    with torch.no_grad():
        losses = torch.cat([
            ((_photo(chunk, m_c, convention) - t_c) ** 2).mean(dim=(1, 2, 3))
            for chunk in grid.split(64)
        ])
    params = grid[int(torch.argmin(losses))].clone()[None]

    for size, steps, lr in ((mid, iterations, 0.03), (n, max(iterations // 4, 1), 0.005)):
        m_s, t_s = pooled(svbrdf, size), pooled(target, size)
        params = params.detach().requires_grad_(True)
        opt = torch.optim.Adam([params], lr=lr)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
        for _ in range(steps):
            opt.zero_grad()
            loss = ((_photo(params, m_s, convention) - t_s) ** 2).mean()
            loss.backward()
            opt.step()
            sched.step()
            with torch.no_grad():
                params[:, 2].clamp_(0.2, 10.0)
    params = params.detach()
    with torch.no_grad():
        image = torch.round(_photo(params, svbrdf[None], convention) * 255) / 255
        rmse = float(((image[0] - target) ** 2).mean().sqrt())
    p = params[0].tolist()
    return rmse, (p[0], p[1], p[2]), math.exp(p[3])


def find_pairs(data_dir: Path | str) -> list[tuple[str, Path, Path]]:
    """``(name, input strip, gt strip)`` for every ``input/*.png`` with a same-named ``gt/*.png``."""
    root = Path(data_dir)
    if not (root / "input").is_dir() or not (root / "gt").is_dir():
        raise DatasetError(f"{root}: expected folders input/ and gt/ (the des19 layout)")
    pairs = [(p.stem, p, root / "gt" / p.name) for p in sorted((root / "input").glob("*.png"))
             if (root / "gt" / p.name).is_file()]
    if not pairs:
        raise DatasetError(f"{root}: no input/*.png with a same-named gt/*.png")
    return pairs


def run_fidelity(
    data_dir: Path | str,
    *,
    convention: FidelityConvention = DEFAULT_CONVENTION,
    iterations: int = 60,
    names: Sequence[str] | None = None,
    progress: Callable[[LightFit], None] | None = None,
) -> FidelityReport:
    """Fit every des19 pair in ``data_dir`` (or those in ``names``); ``progress`` gets each fit."""
    fits = []
    for name, input_path, gt_path in find_pairs(data_dir):
        if names is not None and name not in names:
            continue
        inp = _read_rgb(input_path)
        gt = _read_rgb(gt_path)
        side = inp.shape[0]
        if inp.shape[1] < side or gt.shape[1] != 4 * gt.shape[0]:
            raise DatasetError(f"{input_path.name}: unexpected strip shapes {inp.shape[:2]} / {gt.shape[:2]}")
        target = torch.from_numpy(inp[:, :side]).permute(2, 0, 1).contiguous()
        if side != convention.size:
            target = F.interpolate(target[None], size=convention.size, mode="area")[0]
        svbrdf = decode_gt_strip(torch.from_numpy(gt).permute(2, 0, 1).contiguous(), convention)
        rmse, light, intensity = fit_light(svbrdf, target, convention=convention, iterations=iterations)
        fit = LightFit(name, rmse, light, intensity)
        fits.append(fit)
        if progress is not None:
            progress(fit)
    if not fits:
        raise DatasetError(f"{data_dir}: none of the requested images found")
    return FidelityReport(tuple(fits), convention)


def spread_from_fits(fits: Sequence[LightFit], convention: FidelityConvention = DEFAULT_CONVENTION,
                     ) -> dict[str, dict[str, float]]:
    """Mean, std, min, max of the fitted light x, y, z, height ratio (z / camera height) and
    ``ln(I / z²)`` (the flash irradiance below it), as stored in :class:`FlashSpread`."""
    cam_z = camera_distance(convention.fov_deg)
    arr = np.array([[*f.light, f.light[2] / cam_z, math.log(f.intensity / f.light[2] ** 2)] for f in fits])
    keys = ("x", "y", "z", "height_ratio", "log_irradiance")
    return {
        k: {"mean": float(arr[:, i].mean()), "std": float(arr[:, i].std(ddof=1)) if len(arr) > 1 else 0.0,
            "min": float(arr[:, i].min()), "max": float(arr[:, i].max())}
        for i, k in enumerate(keys)
    }


def flash_spread(spread: dict[str, dict[str, float]], base: FlashSpread | None = None) -> FlashSpread:
    """A :class:`FlashSpread` with the offsets, heights and irradiances of a fitted ``spread``."""
    from dataclasses import replace

    base = base or FlashSpread()
    return replace(
        base,
        offset_xy_mean=(spread["x"]["mean"], spread["y"]["mean"]),
        offset_xy_std=(spread["x"]["std"], spread["y"]["std"]),
        height_ratio_mean=spread["height_ratio"]["mean"],
        height_ratio_std=spread["height_ratio"]["std"],
        log_irradiance_mean=spread["log_irradiance"]["mean"],
        log_irradiance_std=spread["log_irradiance"]["std"],
    )
