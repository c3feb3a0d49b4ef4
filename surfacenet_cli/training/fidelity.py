"""Fidelity of the renderer to the des19 reference flash renders (torch).

The first 256² tile of each ``des19/input/NAME.png`` strip is the dataset authors' flash rendering
of the material ``des19/gt/NAME.png`` (a 2048×512 strip [normal | diffuse | roughness | specular]).
Per image only the lights' **positions and intensities** are fitted (the flash's position and
intensity and, by default, a distant "ambient" light's direction and irradiance: the references
show second highlights); everything else is the single global :class:`FidelityConvention` (how
maps are decoded, the camera, the light model, the photo encoding). The mean RMSE over the images (8-bit values in [0, 1]) measures how close our renderer
and conventions are to the authors'; the spread of the fitted lights is what training scenes are
randomised over (:class:`surfacenet_cli.rendering.scenes.FlashSpread`).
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
from ..rendering.photo import linear_to_srgb
from ..rendering.render import render
from ..rendering.scenes import FlashSpread, Scene, camera_distance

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
    "flash_spread",
]


@dataclass(frozen=True)
class FidelityConvention:
    """The global conventions under which our renders match the authors' (see docs/renderer.md).

    Attributes:
        fov_deg: camera full field of view; the camera is at height ``1 / tan(fov / 2)``
            (40° -> 2.75, as in Deschaintre et al.'s scenes).
        camera_follows_flash: the camera is above the flash's (x, y) (a phone moved as a whole)
            rather than above the patch centre.
        gamma: photo encoding of the clipped linear radiance: ``"2.2"`` (``x ** (1 / 2.2)``) or
            ``"srgb"``.
        diffuse_srgb, specular_srgb: decode these maps from sRGB (False: stored linear).
        flip_green: flip the normal map's Y (DirectX storage).
        roughness_offset: stored roughness ``r`` is used as ``o + (1 − o)·r`` (Deschaintre et al.'s
            generator lifts it with ``o = 0.1`` against mirror-like pixels).
        cone_exponent: flash cone exponent (0 = isotropic point light).
        cone_aim: where the flash's cone points: ``"down"`` (``-z``) or ``"centre"`` (the patch centre).
        size: resolution of the comparison (maps area-averaged from 512², normals renormalised).
        ambient: besides the flash, a distant light (directional, no falloff, as the "ambient" light
            of Deschaintre et al.'s generator) whose direction and irradiance are fitted per image too.
    """

    fov_deg: float = 2 * math.degrees(math.atan(1 / 2.75))
    camera_follows_flash: bool = True
    gamma: str = "2.2"
    diffuse_srgb: bool = False
    specular_srgb: bool = False
    flip_green: bool = False
    roughness_offset: float = 0.05
    cone_exponent: float = 0.0
    cone_aim: str = "down"
    size: int = 256
    ambient: bool = True


DEFAULT_CONVENTION = FidelityConvention()


@dataclass(frozen=True)
class LightFit:
    """One fitted image: flash ``light`` ``(x, y, z)`` in patch units, its radiant ``intensity``, the
    ``rmse``; with an ambient light, ``ambient`` = (direction x, y, z, irradiance)."""

    name: str
    rmse: float
    light: tuple[float, float, float]
    intensity: float
    ambient: tuple[float, float, float, float] | None = None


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
    rough = convention.roughness_offset + (1 - convention.roughness_offset) * rough[:1]
    maps = torch.cat([diffuse, normal, rough, spec], 0)[None]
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
    """``params`` ``(B, 4)`` = (x, y, z, ln I) of the flash, or ``(B, 7)`` with (u, v, ln E) of a distant
    light of direction ``normalize(u, v, 1)`` and irradiance ``E`` -> scenes with the convention's camera."""
    b = params.shape[0]
    cam = torch.zeros(b, 3, dtype=params.dtype)
    cam[:, 2] = camera_distance(convention.fov_deg)
    if convention.camera_follows_flash:
        cam = torch.cat([params[:, :2], cam[:, 2:]], 1)
    pos = params[:, None, :3]
    if convention.cone_aim == "centre":
        axis = -pos
    elif convention.cone_aim == "down":
        axis = torch.zeros(b, 1, 3, dtype=params.dtype)
        axis[..., 2] = -1.0
    else:
        raise ValueError(f"unknown cone_aim {convention.cone_aim!r}; valid: down, centre")
    if params.shape[1] == 7:
        uv1 = torch.cat([params[:, 4:6], torch.ones(b, 1, dtype=params.dtype)], 1)
        dirs = F.normalize(uv1, dim=1)[:, None, :]
        irr = torch.exp(params[:, 6:7])[:, None, :].expand(b, 1, 3)
    else:
        dirs = torch.zeros(b, 0, 3, dtype=params.dtype)
        irr = torch.zeros(b, 0, 3, dtype=params.dtype)
    return Scene(
        camera=cam,
        light_pos=pos,
        light_intensity=torch.exp(params[:, 3:4])[:, None, :].expand(b, 1, 3),
        light_axis=axis,
        light_exponent=torch.full((b, 1), convention.cone_exponent, dtype=params.dtype),
        dir_direction=dirs,
        dir_irradiance=irr,
    )


def _photo(params: torch.Tensor, svbrdf: torch.Tensor, convention: FidelityConvention) -> torch.Tensor:
    b = params.shape[0]
    return encode_photo(render(svbrdf.expand(b, -1, -1, -1), _scene(params, convention)), convention.gamma)


def _grid_best(candidates: torch.Tensor, svbrdf: torch.Tensor, target: torch.Tensor,
               convention: FidelityConvention) -> torch.Tensor:
    with torch.no_grad():
        losses = torch.cat([
            ((_photo(chunk, svbrdf, convention) - target) ** 2).mean(dim=(1, 2, 3))
            for chunk in candidates.split(64)
        ])
    return candidates[int(torch.argmin(losses))].clone()[None]


def _adam(params: torch.Tensor, svbrdf: torch.Tensor, target: torch.Tensor, convention: FidelityConvention,
          steps: int, lr: float) -> torch.Tensor:
    params = params.detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([params], lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        opt.zero_grad()
        loss = ((_photo(params, svbrdf, convention) - target) ** 2).mean()
        loss.backward()
        opt.step()
        sched.step()
        with torch.no_grad():
            params[:, 2].clamp_(0.2, 10.0)
    return params.detach()


@dataclass(frozen=True)
class _Fit:
    rmse: float
    light: tuple[float, float, float]
    intensity: float
    ambient: tuple[float, float, float, float] | None  # direction (x, y, z), irradiance


def fit_light(
    svbrdf: torch.Tensor,
    target: torch.Tensor,
    *,
    convention: FidelityConvention = DEFAULT_CONVENTION,
    iterations: int = 60,
) -> tuple[float, tuple[float, float, float], float]:
    """Fit the flash (position, intensity) so that our render of ``svbrdf`` matches ``target``.

    Shapes: ``svbrdf`` ``(10, N, N)`` in the conventions, ``target`` ``(3, N, N)`` encoded values.
    A coarse grid at N/4 (positions over the patch, heights, intensities) seeds Adam at N/2; with
    ``convention.ambient`` a grid over the distant light's direction and irradiance (and a dimmer
    flash) seeds a second Adam run; a few Adam steps at N refine. Returns ``(rmse of the 8-bit
    render, flash (x, y, z), flash intensity)`` (:func:`run_fidelity` also reports the ambient light).
    """
    fit = _fit(svbrdf, target, convention, iterations)
    return fit.rmse, fit.light, fit.intensity


def _fit(svbrdf: torch.Tensor, target: torch.Tensor, convention: FidelityConvention, iterations: int) -> _Fit:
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
    m_c, t_c = pooled(svbrdf, coarse), pooled(target, coarse)
    params = _grid_best(torch.cartesian_prod(xs, xs, zs, log_i), m_c, t_c, convention)
    m_m, t_m = pooled(svbrdf, mid), pooled(target, mid)
    params = _adam(params, m_m, t_m, convention, iterations, 0.03)
    if convention.ambient:
        # The distant light's highlight can be anywhere: grid its direction and irradiance with the
        # flash fixed, then refine everything together.
        uv = torch.linspace(-1.2, 1.2, 9)
        log_e = torch.tensor([-3.0, -1.5, 0.0])
        amb = torch.cartesian_prod(uv, uv, log_e)
        # The flash fit has absorbed some of the ambient light: also try it dimmer.
        flashes = params.repeat(3, 1)
        flashes[:, 3] += torch.tensor([0.0, -0.3, -0.7])
        candidates = torch.cat([flashes.repeat_interleave(amb.shape[0], 0), amb.repeat(3, 1)], 1)
        none = torch.cat([params, torch.tensor([[0.0, 0.0, -12.0]])], 1)
        params = _grid_best(torch.cat([none, candidates]), m_c, t_c, convention)
        params = _adam(params, m_m, t_m, convention, iterations, 0.03)
    m_f, t_f = pooled(svbrdf, n), pooled(target, n)
    params = _adam(params, m_f, t_f, convention, max(iterations // 4, 1), 0.005)
    with torch.no_grad():
        image = torch.round(_photo(params, m_f, convention) * 255) / 255
        rmse = float(((image[0] - target) ** 2).mean().sqrt())
    p = params[0].tolist()
    ambient = None
    if len(p) == 7:
        d = F.normalize(torch.tensor([p[4], p[5], 1.0]), dim=0).tolist()
        ambient = (d[0], d[1], d[2], math.exp(p[6]))
    return _Fit(rmse, (p[0], p[1], p[2]), math.exp(p[3]), ambient)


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
        result = _fit(svbrdf, target, convention, iterations)
        fit = LightFit(name, result.rmse, result.light, result.intensity, result.ambient)
        fits.append(fit)
        if progress is not None:
            progress(fit)
    if not fits:
        raise DatasetError(f"{data_dir}: none of the requested images found")
    return FidelityReport(tuple(fits), convention)


def spread_from_fits(fits: Sequence[LightFit], convention: FidelityConvention = DEFAULT_CONVENTION,
                     ) -> dict[str, dict[str, float]]:
    """Mean, std, min, max of the fitted flash x, y, z, height ratio (z / camera height),
    ``ln(I / z²)`` (the flash irradiance below it) and, with ambient lights, their ``u = dx/dz``,
    ``v = dy/dz`` and ``ln(E_ambient / E_flash)`` (over the images where it is lit, whose
    fraction is ``ambient_fraction``): the quantities :class:`FlashSpread` stores."""
    cam_z = camera_distance(convention.fov_deg)

    def stats(values: Sequence[float]) -> dict[str, float]:
        a = np.asarray(values, dtype=np.float64)
        return {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if a.size > 1 else 0.0,
                "min": float(a.min()), "max": float(a.max())}

    e_flash = [f.intensity / f.light[2] ** 2 for f in fits]
    out = {
        "x": stats([f.light[0] for f in fits]),
        "y": stats([f.light[1] for f in fits]),
        "z": stats([f.light[2] for f in fits]),
        "height_ratio": stats([f.light[2] / cam_z for f in fits]),
        "log_irradiance": stats([math.log(e) for e in e_flash]),
    }
    # Ambient lights fitted dimmer than 1 % of the flash are absent in that image.
    lit = [(f.ambient, e) for f, e in zip(fits, e_flash, strict=True)
           if f.ambient is not None and f.ambient[3] > 0.01 * e]
    if any(f.ambient is not None for f in fits):
        out["ambient_fraction"] = stats([len(lit) / len(fits)])
    if lit:
        out["ambient_u"] = stats([a[0] / a[2] for a, _ in lit])
        out["ambient_v"] = stats([a[1] / a[2] for a, _ in lit])
        out["ambient_log_ratio"] = stats([math.log(a[3] / e) for a, e in lit])
    return out


def flash_spread(spread: dict[str, dict[str, float]], convention: FidelityConvention = DEFAULT_CONVENTION,
                 base: FlashSpread | None = None) -> FlashSpread:
    """A :class:`FlashSpread` with the offsets, heights, irradiances (and ambient lights) of a
    fitted ``spread`` (the camera is above the patch centre in the fits, so offsets = positions)."""
    from dataclasses import replace

    base = base or FlashSpread()
    xy_mean = (spread["x"]["mean"], spread["y"]["mean"])
    xy_std = (spread["x"]["std"], spread["y"]["std"])
    if convention.camera_follows_flash:
        # Camera and flash move together: the fitted positions are the camera's; the flash keeps
        # a small offset from the lens (the base spread's).
        where = {"camera_xy_mean": xy_mean, "camera_xy_std": xy_std}
    else:
        where = {"offset_xy_mean": xy_mean, "offset_xy_std": xy_std}
    out = replace(
        base,
        **where,
        height_ratio_mean=spread["height_ratio"]["mean"],
        height_ratio_std=spread["height_ratio"]["std"],
        log_irradiance_mean=spread["log_irradiance"]["mean"],
        log_irradiance_std=spread["log_irradiance"]["std"],
    )
    if "ambient_u" in spread:
        out = replace(
            out,
            ambient_probability=spread["ambient_fraction"]["mean"],
            ambient_uv_std=math.sqrt((spread["ambient_u"]["std"] ** 2 + spread["ambient_v"]["std"] ** 2) / 2),
            ambient_log_ratio_mean=spread["ambient_log_ratio"]["mean"],
            ambient_log_ratio_std=spread["ambient_log_ratio"]["std"],
        )
    return out
