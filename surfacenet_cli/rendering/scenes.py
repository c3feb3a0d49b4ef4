"""Scenes for the SVBRDF renderer: a camera and lights above the material patch (torch).

Geometry (patch units)
----------------------
The material is a flat patch spanning ``[-1, 1]²`` in the plane ``z = 0``; ``x`` grows to the right
(image columns), ``y`` grows upwards (image row 0 is ``y = +1``), ``z`` points out of the surface
towards the camera. The image is the patch itself: pixel ``(i, j)`` shows the patch point under it,
so the camera position only sets the view direction of each pixel (a pinhole camera above the
centre with full field of view ``fov`` sees exactly the patch from ``distance = 1 / tan(fov / 2)``).

Lights
------
* point lights: position, radiant intensity ``I`` (linear RGB, per steradian), inverse-square
  falloff, optional cone falloff ``cos(angle to the light's axis) ** exponent`` (a phone flash is a
  point or a small disc of points);
* directional lights: direction towards the light and irradiance ``E`` on a surface facing it
  (a sky is many of them, a sun one).

A white Lambertian surface under a point light of intensity ``I`` at distance ``d`` straight above
has radiance ``I / (π d²)``; under a directional light of irradiance ``E`` at normal incidence,
``E / π``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields, replace

import torch

from ..errors import InputError

__all__ = [
    "Scene",
    "FlashSpread",
    "DEFAULT_FLASH_SPREAD",
    "TilePlacement",
    "TileScenes",
    "place_scene",
    "sample_tile_scenes",
    "DEFAULT_FOV_DEG",
    "DEFAULT_FLASH_INTENSITY",
    "camera_distance",
    "flash_scene",
    "natural_scene",
    "relighting_scenes",
    "paper_eval_scenes",
    "sample_scenes",
    "concat_scenes",
    "SCENES",
    "make_scene",
    "flash_position",
    "light_offset_channels",
]

#: Full field of view of the default camera; the patch fills the frame at distance 1/tan(fov/2).
DEFAULT_FOV_DEG: float = 40.0
#: ``ln(I / h²)`` of the des19 flashes (mean of the fits of ``surfacenet fidelity``, see FlashSpread).
_FITTED_LOG_IRRADIANCE: float = 1.79
#: Radiant intensity of the default flash: the fitted mean irradiance from the default camera height.
DEFAULT_FLASH_INTENSITY: float = math.exp(_FITTED_LOG_IRRADIANCE) / math.tan(math.radians(DEFAULT_FOV_DEG) / 2) ** 2


@dataclass(frozen=True)
class Scene:
    """A batch of scenes; every tensor has the batch first. Treat instances as immutable.

    Attributes:
        camera: ``(B, 3)`` camera centre.
        light_pos: ``(B, L, 3)`` point-light positions.
        light_intensity: ``(B, L, 3)`` radiant intensities, linear RGB (0 = unused slot).
        light_axis: ``(B, L, 3)`` unit axes of the lights' cones (where each light points).
        light_exponent: ``(B, L)`` cone exponents (0 = isotropic).
        dir_direction: ``(B, K, 3)`` unit directions towards directional lights.
        dir_irradiance: ``(B, K, 3)`` irradiance on a surface facing each directional light.
    """

    camera: torch.Tensor
    light_pos: torch.Tensor
    light_intensity: torch.Tensor
    light_axis: torch.Tensor
    light_exponent: torch.Tensor
    dir_direction: torch.Tensor
    dir_irradiance: torch.Tensor

    def __post_init__(self) -> None:
        b = self.camera.shape[0]
        if self.camera.shape != (b, 3):
            raise ValueError(f"camera must be (B, 3), got {tuple(self.camera.shape)}")
        n_lights = self.light_pos.shape[1] if self.light_pos.dim() == 3 else -1
        for name, shape in (
            ("light_pos", (b, n_lights, 3)),
            ("light_intensity", (b, n_lights, 3)),
            ("light_axis", (b, n_lights, 3)),
            ("light_exponent", (b, n_lights)),
        ):
            if tuple(getattr(self, name).shape) != shape:
                raise ValueError(f"{name} must be {shape}, got {tuple(getattr(self, name).shape)}")
        k = self.dir_direction.shape[1] if self.dir_direction.dim() == 3 else -1
        for name in ("dir_direction", "dir_irradiance"):
            if tuple(getattr(self, name).shape) != (b, k, 3):
                raise ValueError(f"{name} must be {(b, k, 3)}, got {tuple(getattr(self, name).shape)}")

    @property
    def batch_size(self) -> int:
        return self.camera.shape[0]

    @property
    def device(self) -> torch.device:
        return self.camera.device

    def _map(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> Scene:
        return Scene(**{f.name: fn(getattr(self, f.name)) for f in fields(self)})

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Scene:
        """The same scene on ``device`` / in ``dtype``."""
        return self._map(lambda t: t.to(device=device, dtype=dtype))

    def repeat(self, n: int) -> Scene:
        """The batch tiled ``n`` times: ``[s0 .. sB-1, s0 .. sB-1, ...]``.

        Pairs with ``svbrdf.repeat_interleave(B_scenes, 0)`` to render every material under every
        scene of this batch.
        """
        return self._map(lambda t: t.repeat(n, *([1] * (t.dim() - 1))))

    def select(self, index: torch.Tensor | Sequence[int]) -> Scene:
        """The scenes at ``index`` (batch items)."""
        idx = torch.as_tensor(index, dtype=torch.long, device=self.device)
        return self._map(lambda t: t.index_select(0, idx))


def _empty_dirs(b: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    z = torch.zeros(b, 0, 3, device=device)
    return z, z.clone()


def _pad_lights(scene: Scene, n_points: int, n_dirs: int) -> Scene:
    b, lp, kd = scene.batch_size, scene.light_pos.shape[1], scene.dir_direction.shape[1]
    dev = scene.device

    def pad(t: torch.Tensor, n: int, fill: float = 0.0) -> torch.Tensor:
        extra = torch.full((b, n - t.shape[1], *t.shape[2:]), fill, device=dev, dtype=t.dtype)
        return torch.cat([t, extra], dim=1)

    axis = pad(scene.light_axis, n_points)
    axis[:, lp:, 2] = -1.0
    direction = pad(scene.dir_direction, n_dirs)
    direction[:, kd:, 2] = 1.0  # unused slots still need a unit vector
    return replace(
        scene,
        light_pos=pad(scene.light_pos, n_points),
        light_intensity=pad(scene.light_intensity, n_points),
        light_axis=axis,
        light_exponent=pad(scene.light_exponent, n_points),
        dir_direction=direction,
        dir_irradiance=pad(scene.dir_irradiance, n_dirs),
    )


def concat_scenes(scenes: Sequence[Scene]) -> Scene:
    """Concatenate batches, padding light lists with unused (zero-intensity) slots."""
    if not scenes:
        raise ValueError("concat_scenes needs at least one scene")
    n_points = max(s.light_pos.shape[1] for s in scenes)
    n_dirs = max(s.dir_direction.shape[1] for s in scenes)
    padded = [_pad_lights(s, n_points, n_dirs) for s in scenes]
    return Scene(**{f.name: torch.cat([getattr(s, f.name) for s in padded], 0) for f in fields(Scene)})


def camera_distance(fov_deg: float | torch.Tensor) -> float | torch.Tensor:
    """Height at which a pinhole camera with full field of view ``fov_deg`` sees exactly ``[-1, 1]²``."""
    if isinstance(fov_deg, torch.Tensor):
        return 1.0 / torch.tan(torch.deg2rad(fov_deg) / 2)
    return 1.0 / math.tan(math.radians(fov_deg) / 2)


def _batched(value: float | Sequence[float] | torch.Tensor, b: int, width: int,
             device: torch.device) -> torch.Tensor:
    t = torch.as_tensor(value, dtype=torch.float32, device=device)
    if width == 1:
        return t.reshape(-1).expand(b).clone() if t.numel() in (1, b) else _bad(value, b, width)
    if t.numel() == width:
        return t.reshape(1, width).expand(b, width).clone()
    if t.shape == (b, width):
        return t.clone()
    return _bad(value, b, width)


def _bad(value: object, b: int, width: int) -> torch.Tensor:
    raise ValueError(f"expected a scalar/({width},) value or a ({b}, {width}) tensor, got {value!r}")


def _disc_offsets(points: int, radius: float) -> torch.Tensor:
    """``(points, 2)`` offsets: the centre and a ring, approximating a flash of finite size."""
    if points <= 1:
        return torch.zeros(1, 2)
    angles = torch.arange(points - 1, dtype=torch.float32) * (2 * math.pi / (points - 1))
    ring = torch.stack([torch.cos(angles), torch.sin(angles)], 1) * radius
    return torch.cat([torch.zeros(1, 2), ring], 0)


def flash_scene(
    batch: int = 1,
    *,
    camera_xy: Sequence[float] | torch.Tensor = (0.0, 0.0),
    fov_deg: float | torch.Tensor = DEFAULT_FOV_DEG,
    light_offset: Sequence[float] | torch.Tensor = (0.0, 0.0, 0.0),
    intensity: float | torch.Tensor = DEFAULT_FLASH_INTENSITY,
    colour: Sequence[float] | torch.Tensor = (1.0, 1.0, 1.0),
    cone_exponent: float | torch.Tensor = 0.0,
    disc_points: int = 1,
    disc_radius: float = 0.025,
    device: torch.device | str | None = None,
) -> Scene:
    """A phone-like camera with its flash: the light sits at the camera plus ``light_offset``.

    Args:
        batch: number of scenes.
        camera_xy: ``(2,)`` or ``(B, 2)``; the camera is at height :func:`camera_distance` (fov).
        fov_deg: scalar or ``(B,)`` full field of view.
        light_offset: ``(3,)`` or ``(B, 3)`` flash position relative to the camera.
        intensity: scalar or ``(B,)`` total radiant intensity of the flash.
        colour: ``(3,)`` or ``(B, 3)`` RGB factors of the intensity.
        cone_exponent: scalar or ``(B,)``; the flash points straight down (``-z``).
        disc_points: 1 = a point flash; more = a centre and a ring of ``disc_points - 1`` points of
            radius ``disc_radius`` sharing the intensity.
    """
    dev = torch.device(device) if device is not None else torch.device("cpu")
    b = batch
    fov = _batched(fov_deg, b, 1, dev)
    cam = torch.cat([_batched(camera_xy, b, 2, dev), camera_distance(fov)[:, None]], 1)
    centre = cam + _batched(light_offset, b, 3, dev)
    offsets = _disc_offsets(disc_points, disc_radius).to(dev)
    n = offsets.shape[0]
    pos = centre[:, None, :].repeat(1, n, 1)
    pos[..., :2] = pos[..., :2] + offsets[None]
    inten = _batched(intensity, b, 1, dev)[:, None] * _batched(colour, b, 3, dev)
    axis = torch.zeros(b, n, 3, device=dev)
    axis[..., 2] = -1.0
    dirs, irr = _empty_dirs(b, dev)
    return Scene(
        camera=cam,
        light_pos=pos,
        light_intensity=(inten / n)[:, None, :].expand(b, n, 3).clone(),
        light_axis=axis,
        light_exponent=_batched(cone_exponent, b, 1, dev)[:, None].expand(b, n).clone(),
        dir_direction=dirs,
        dir_irradiance=irr,
    )


def paper_eval_scenes(
    *,
    fov_deg: float = DEFAULT_FOV_DEG,
    intensity: float = DEFAULT_FLASH_INTENSITY,
    device: torch.device | str | None = None,
) -> Scene:
    """The paper's 5 evaluation renderings: camera + co-located flash above the centre and above
    the centres of the four quadrants ``(±0.5, ±0.5)``; batch of 5, in that order
    (centre, top-left, top-right, bottom-left, bottom-right)."""
    xy = torch.tensor([[0.0, 0.0], [-0.5, 0.5], [0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])
    return flash_scene(5, camera_xy=xy, fov_deg=fov_deg, intensity=intensity, device=device)


@dataclass(frozen=True)
class FlashSpread:
    """Distribution of randomised flash scenes (fitted to the des19 reference renders).

    Positions are relative to the camera, heights relative to the camera distance; intensities
    are expressed as the irradiance ``I / h²`` the flash delivers at the patch point below it, so
    a different field of view keeps the exposure.

    Attributes:
        offset_xy_mean, offset_xy_std: flash position − camera position in x, y (patch units).
        height_ratio_mean, height_ratio_std: flash height / camera height.
        log_irradiance_mean, log_irradiance_std: ``ln(I / h²)``.
        fov_range_deg: uniform range of the full field of view.
        camera_xy_mean, camera_xy_std: camera position over the patch (normal, per axis); the
            flash moves with it (a phone held over different points of the patch).
        cone_exponent: flash cone exponent.
        disc_probability: chance of a disc flash (7 points) instead of a point.
        disc_radius: radius of the disc.
        ambient_probability: chance of a distant "ambient" light besides the flash (the des19
            renders have one): a directional light along ``normalize(u, v, 1)``, ``u, v ~ N(0, ambient_uv_std)``.
        ambient_log_ratio_mean, ambient_log_ratio_std: ``ln(E_ambient / E_flash)``, irradiances
            facing each light, ``E_flash = I / h²``.
    """

    # Defaults: fitted to the 16 des19 reference renders by `surfacenet fidelity` (camera and flash
    # move together over the patch; a distant ambient light in 10 of 16 images). Mean positions are
    # centred and x/y pooled, since training flips and rotates the maps; see docs/renderer.md.
    offset_xy_mean: tuple[float, float] = (0.0, 0.0)
    offset_xy_std: tuple[float, float] = (0.05, 0.05)
    height_ratio_mean: float = 0.54
    height_ratio_std: float = 0.16
    log_irradiance_mean: float = _FITTED_LOG_IRRADIANCE
    log_irradiance_std: float = 0.49
    fov_range_deg: tuple[float, float] = (35.0, 50.0)
    camera_xy_mean: tuple[float, float] = (0.0, 0.0)
    camera_xy_std: float | tuple[float, float] = 0.30
    cone_exponent: float = 0.0
    disc_probability: float = 0.3
    disc_radius: float = 0.025
    ambient_probability: float = 0.625
    ambient_uv_std: float = 0.71
    ambient_log_ratio_mean: float = -2.39
    ambient_log_ratio_std: float = 1.23


DEFAULT_FLASH_SPREAD = FlashSpread()


@dataclass(frozen=True)
class TilePlacement:
    """Where a training crop sits in the phone photo it is a tile of (tile-faithful training).

    ``surfacenet capture`` cuts a phone photo (up to 2048² and beyond) into tiles at native
    resolution, so most tiles never contain the flash's highlight. This places the crop as such a
    tile: the photo's side is ``k`` times the crop's (``k = 1``: the crop is the whole photo, the
    paper's setting); the phone (camera and flash with the spread's offsets, height ratio and
    disc, at the height that sees exactly the photo) is above the photo's centre. In crop units
    the phone's scene is the spread's scene for the photo scaled by ``k`` and moved by
    ``offset = photo centre − crop centre`` (:func:`place_scene`): the camera is at
    ``(offset, k · camera_distance(fov))``, flash offsets and disc radius are ``k`` times the
    spread's, the intensity ``k²`` times, so the irradiance below the flash (the spread's
    ``ln(I / h²)``) is unchanged.

    Distribution (per item):

    * with probability ``centre_probability``: ``k = 1``, the spread's camera jitter and field of
      view, exactly the scenes drawn without placement;
    * otherwise ``ln k`` uniform in ``ln scale_range``, and the crop's position uniform over the
      photo where the crop fits: ``offset ~ U[−(k − 1), k − 1]²`` (crop units), no further jitter;
      the field of view is the whole photo's, uniform in ``fov_range_deg`` (``None``: the
      spread's).

    Why these defaults: capture's advised tile is 192 px (the training crop, 64 px overlap; the
    contract's fallback is 256 px), and a 2048² photo in 192-px tiles gives ``k = 2048 / 192 ≈
    10.7`` (256-px tiles: 8, 512-px tiles: 4). Larger photos add tiles that look like those of
    ``k ≈ 10``: a tile's light and view directions vary ~``1/k`` as much as the photo's, and the
    angles at which tiles see the flash are set by the position, which is uniform over the photo
    for every ``k``. Log-uniform gives every octave of photo-to-tile ratio the same weight. A
    third of the items stay in the paper's setting, which the des19 validation renders (and the
    flash-centred photos people take of small samples) are. The des19 fit (35–50°) describes the
    paper's crops; a phone's main camera (23–26 mm equivalent) sees 53–57° across the short side
    of its 4:3 frame and 67–72° across the long side, hence 55–72° for the whole photo.

    Attributes:
        centre_probability: share of items with ``k = 1``.
        scale_range: ``(k_min, k_max)``, ``1 <= k_min <= k_max``, for the other items.
        fov_range_deg: full field of view of the whole photo for ``k > 1``, or ``None``.
        height_ratio: flash height / camera height for ``k > 1``, or ``None`` (the spread's
            fitted 0.54 ± 0.16). A phone's flash sits beside its lens, ~1 cm from it at 20–100 cm
            from the surface: 1.0. The fitted ratio, under a phone's field of view, would light the
            corners of a flat white photo with 0.14 of the centre's irradiance instead of ~0.4.
    """

    centre_probability: float = 0.35
    scale_range: tuple[float, float] = (1.0, 10.7)
    fov_range_deg: tuple[float, float] | None = (55.0, 72.0)
    height_ratio: float | None = 1.0

    def __post_init__(self) -> None:
        lo, hi = self.scale_range
        if not 0.0 <= self.centre_probability <= 1.0:
            raise InputError(f"placement.centre_probability must be in [0, 1], got {self.centre_probability}")
        if not 1.0 <= lo <= hi:
            raise InputError(f"placement.scale_range must be (k_min, k_max) with 1 <= k_min <= k_max, got {self.scale_range}")
        if self.fov_range_deg is not None and not 0.0 < self.fov_range_deg[0] <= self.fov_range_deg[1] < 180.0:
            raise InputError(f"placement.fov_range_deg must be (lo, hi) with 0 < lo <= hi < 180, got {self.fov_range_deg}")
        if self.height_ratio is not None and not 0.2 <= self.height_ratio <= 1.5:
            raise InputError(f"placement.height_ratio must be in [0.2, 1.5] or null, got {self.height_ratio}")

    @classmethod
    def coerce(cls, value: TilePlacement | Mapping[str, object] | None) -> TilePlacement | None:
        """``value`` as a placement: a :class:`TilePlacement`, a dict of its fields (as in a
        config's ``data.scenes.placement``; lists become tuples) or ``None`` (no placement).

        Raises:
            InputError: an unknown key (the message lists the valid ones) or a bad value.
        """
        if value is None or isinstance(value, TilePlacement):
            return value
        if not isinstance(value, Mapping):
            raise InputError(f"placement must be a TilePlacement, a dict or None, got {type(value).__name__}")
        valid = [f.name for f in fields(cls)]
        unknown = sorted(set(value) - set(valid))
        if unknown:
            raise InputError(f"unknown placement key(s) {', '.join(map(repr, unknown))}; valid keys: {', '.join(valid)}")
        try:
            return cls(**{k: tuple(float(x) for x in v) if isinstance(v, (list, tuple)) else v
                          for k, v in value.items()})
        except (TypeError, ValueError) as exc:
            raise InputError(f"bad placement {dict(value)!r}: {exc}") from None

    def sample(self, batch: int, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(scale, offset)``: ``(B,)`` ratios ``k`` and ``(B, 2)`` photo centre − crop centre
        (crop units), drawn on the CPU as the class docstring says (4 draws per item)."""
        g = generator
        centre = _rand((batch,), g).cpu() < self.centre_probability
        lo, hi = math.log(self.scale_range[0]), math.log(self.scale_range[1])
        scale = torch.exp(lo + (hi - lo) * _rand((batch,), g).cpu())
        scale = torch.where(centre, 1.0, scale)
        offset = (_rand((batch, 2), g).cpu() * 2 - 1) * (scale - 1)[:, None]
        return scale, offset


def place_scene(photo: Scene, scale: torch.Tensor | float, offset: torch.Tensor | Sequence[float]) -> Scene:
    """The scene of a photo, in the units of a crop of it (a similarity transform).

    ``photo`` is in photo units (the photo spans ``[-1, 1]²``); the crop spans ``[-1, 1]²`` in
    its own units, the photo is ``scale`` times larger and its centre is at ``offset`` from the
    crop's. Point lights and the camera move to ``scale · p + (offset, 0)``; intensities are
    multiplied by ``scale²``, so every irradiance, and thus the radiance of the crop, is the one
    in the photo (rendering the crop with the result equals cropping a render of the photo).
    Directional lights do not change.

    Shape: ``scale`` scalar or ``(B,)``, ``offset`` ``(2,)`` or ``(B, 2)``.
    """
    b, dev, dt = photo.batch_size, photo.device, photo.camera.dtype
    k = torch.as_tensor(scale, dtype=dt, device=dev).reshape(-1).expand(b)
    xy = torch.as_tensor(offset, dtype=dt, device=dev).reshape(-1, 2).expand(b, 2)
    shift = torch.cat([xy, torch.zeros(b, 1, dtype=dt, device=dev)], 1)
    return replace(
        photo,
        camera=photo.camera * k[:, None] + shift,
        light_pos=photo.light_pos * k[:, None, None] + shift[:, None],
        light_intensity=photo.light_intensity * (k * k)[:, None, None],
    )


@dataclass(frozen=True)
class TileScenes:
    """Scenes of training crops that are tiles of larger photos (see :class:`TilePlacement`).

    Attributes:
        tile: the scene in crop units: render the crop's maps with it.
        photo: the same lights in photo units (the photo spans ``[-1, 1]²``, the camera above its
            centre): the whole photo's exposure is metered with it.
        scale: ``(B,)`` photo side / crop side (1: the crop is the photo).
        offset: ``(B, 2)`` photo centre − crop centre, crop units.
    """

    tile: Scene
    photo: Scene
    scale: torch.Tensor
    offset: torch.Tensor


def _rand(shape: Sequence[int], g: torch.Generator | None) -> torch.Tensor:
    return torch.rand(*shape, generator=g, device=g.device if g is not None else "cpu")


def _randn(shape: Sequence[int], g: torch.Generator | None) -> torch.Tensor:
    return torch.randn(*shape, generator=g, device=g.device if g is not None else "cpu")


def _random_flash(b: int, g: torch.Generator | None, spread: FlashSpread, dev: torch.device,
                  placement: TilePlacement | None = None) -> tuple[Scene, torch.Tensor, torch.Tensor]:
    """Flash scenes over ``spread`` in photo units, and where the crop sits in each photo.

    Returns ``(photo, scale, offset)``: the phone's scene for the photo spanning ``[-1, 1]²``,
    ``(B,)`` photo-to-crop ratios and ``(B, 2)`` photo centre − crop centre in crop units (see
    :func:`place_scene`). Without ``placement`` the crop is the photo (scale 1, offset 0) and the
    draws are those of the fitted spread alone, in their historical order.
    """
    u_fov = _rand((b,), g)
    cam_xy = torch.tensor(spread.camera_xy_mean) + _randn((b, 2), g).cpu() * torch.as_tensor(spread.camera_xy_std)
    off_xy = torch.tensor(spread.offset_xy_mean) + _randn((b, 2), g) * torch.tensor(spread.offset_xy_std)
    ratio = (spread.height_ratio_mean + spread.height_ratio_std * _randn((b,), g).cpu()).clamp(0.2, 1.5)
    log_e = spread.log_irradiance_mean + spread.log_irradiance_std * _randn((b,), g).cpu()
    disc = bool((_rand((1,), g) < spread.disc_probability).item())
    if spread.ambient_probability > 0:
        uv = _randn((b, 2), g).cpu() * spread.ambient_uv_std
        amb_ratio = torch.exp(spread.ambient_log_ratio_mean + spread.ambient_log_ratio_std * _randn((b,), g).cpu())
        on = (_rand((b,), g) < spread.ambient_probability).cpu()
    fov = spread.fov_range_deg[0] + (spread.fov_range_deg[1] - spread.fov_range_deg[0]) * u_fov.cpu()
    scale, offset = torch.ones(b), torch.zeros(b, 2)
    if placement is not None:
        # Drawn after the spread's draws, so a scene without placement keeps its draws.
        scale, offset = placement.sample(b, g)
        tiled = scale > 1
        if placement.fov_range_deg is not None:
            lo, hi = placement.fov_range_deg
            fov = torch.where(tiled, lo + (hi - lo) * u_fov.cpu(), fov)
        if placement.height_ratio is not None:
            ratio = torch.where(tiled, placement.height_ratio, ratio)
        # A tiled photo's camera is above the photo's centre; the tile's position replaces the jitter.
        cam_xy = torch.where(tiled[:, None], 0.0, cam_xy.cpu())
    dist = camera_distance(fov)
    height = dist * ratio
    offset_xyz = torch.cat([off_xy.cpu(), (height - dist)[:, None]], 1)
    intensity = torch.exp(log_e) * height**2
    scene = flash_scene(
        b,
        camera_xy=cam_xy.cpu(),
        fov_deg=fov,
        light_offset=offset_xyz,
        intensity=intensity,
        cone_exponent=spread.cone_exponent,
        disc_points=7 if disc else 1,
        disc_radius=spread.disc_radius,
    )
    if spread.ambient_probability > 0:
        direction = torch.nn.functional.normalize(torch.cat([uv, torch.ones(b, 1)], 1), dim=1)
        irr = (torch.exp(log_e) * amb_ratio * on)[:, None].expand(b, 3)
        scene = replace(scene, dir_direction=direction[:, None], dir_irradiance=irr[:, None].clone())
    return scene.to(dev), scale.to(dev), offset.to(dev)


def _fibonacci_hemisphere(n: int) -> torch.Tensor:
    """``(n, 3)`` near-uniform directions on the upper hemisphere (equal solid angle each)."""
    i = torch.arange(n, dtype=torch.float32) + 0.5
    z = 1.0 - i / n  # uniform in z <=> uniform solid angle
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    r = torch.sqrt((1 - z * z).clamp_min(0))
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], 1)


def _light_colour(temperature: torch.Tensor) -> torch.Tensor:
    """Rough RGB of a light from a warmth parameter in [0, 1] (0 = warm tungsten, 1 = cool daylight)."""
    warm = torch.tensor([1.0, 0.72, 0.45])
    cool = torch.tensor([0.85, 0.93, 1.0])
    c = warm + (cool - warm) * temperature[:, None]
    return c / c[:, 1:2]


def natural_scene(
    batch: int = 1,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    fov_deg: float | torch.Tensor = DEFAULT_FOV_DEG,
    sky_samples: int = 24,
    area_lights: int = 2,
    irradiance: float | torch.Tensor | None = None,
) -> Scene:
    """Natural illumination without environment maps, drawn deterministically from ``generator``.

    Each scene has: a sky (``sky_samples`` directional lights of equal solid angle, randomly
    rotated, radiance graded from horizon to zenith, coloured, brighter towards the sun), a sun
    (one directional light, absent in overcast scenes), and up to ``area_lights`` lamps (each a
    square of 4 points, random size, height and colour). The total irradiance on the flat patch is
    normalised to ``irradiance`` (default: log-normal around the flash spread's irradiance). The
    camera looks down from :func:`camera_distance` (fov) with a small lateral jitter.

    Shape: ``L = 4·area_lights`` point lights, ``K = sky_samples + 1`` directional lights.
    """
    g = generator
    dev = torch.device(device) if device is not None else torch.device("cpu")
    b = batch
    cpu = lambda t: t.cpu()  # noqa: E731 - draws happen on the generator's device, built on the CPU

    # Sky: a rotated Fibonacci hemisphere, radiance from horizon colour to zenith colour.
    base = _fibonacci_hemisphere(sky_samples)
    rot = cpu(_rand((b,), g)) * 2 * math.pi
    c, s = torch.cos(rot)[:, None], torch.sin(rot)[:, None]
    sky_dir = torch.stack(
        [c * base[None, :, 0] - s * base[None, :, 1], s * base[None, :, 0] + c * base[None, :, 1],
         base[None, :, 2].expand(b, -1)], -1
    )
    overcast = cpu(_rand((b,), g)) < 0.3
    sun_elev = torch.deg2rad(10 + 70 * cpu(_rand((b,), g)))
    sun_az = cpu(_rand((b,), g)) * 2 * math.pi
    sun_dir = torch.stack(
        [torch.cos(sun_elev) * torch.cos(sun_az), torch.cos(sun_elev) * torch.sin(sun_az), torch.sin(sun_elev)], 1
    )
    blue = cpu(_rand((b,), g))[:, None] * (~overcast)[:, None]
    zenith = torch.tensor([1.0, 1.0, 1.0]) * (1 - blue) + torch.tensor([0.45, 0.65, 1.0]) * blue
    horizon = torch.tensor([1.0, 0.97, 0.92]).expand(b, 3)
    t = sky_dir[..., 2:3].clamp_min(0).sqrt()
    sky_rad = horizon[:, None] + (zenith[:, None] - horizon[:, None]) * t
    glow = 1 + 2.0 * (~overcast)[:, None] * (sky_dir @ sun_dir[:, :, None]).squeeze(-1).clamp_min(0) ** 8
    sky_irr = sky_rad * glow[..., None] * (2 * math.pi / sky_samples)
    sky_flat = (sky_irr * sky_dir[..., 2:3]).sum(1)[:, 1]  # green channel on the flat patch

    # Sun: irradiance relative to the sky, zero when overcast.
    sun_ratio = torch.exp(math.log(0.5) + math.log(12.0) * cpu(_rand((b,), g))) * (~overcast)
    sun_col = _light_colour(0.5 + 0.5 * cpu(_rand((b,), g)))
    sun_irr = sun_col * (sun_ratio * sky_flat / sun_dir[:, 2].clamp_min(0.1))[:, None]

    # Lamps: squares of 4 points; some slots switched off.
    n_pts = 4 * area_lights
    centre_xy = (cpu(_rand((b, area_lights, 2), g)) * 2 - 1) * 4.0
    height = 1.5 + 4.0 * cpu(_rand((b, area_lights, 1), g))
    size = 1.2 * cpu(_rand((b, area_lights, 1), g))
    corners = torch.tensor([[-0.5, -0.5], [0.5, -0.5], [-0.5, 0.5], [0.5, 0.5]])
    xy = centre_xy[:, :, None, :] + size[:, :, None, :] * corners[None, None]
    pos = torch.cat([xy, height[:, :, None, :].expand(-1, -1, 4, -1)], -1).reshape(b, n_pts, 3)
    on = cpu(_rand((b, area_lights), g)) < 0.5
    lamp_ratio = torch.exp(math.log(0.1) + math.log(20.0) * cpu(_rand((b, area_lights), g))) * on
    lamp_col = _light_colour(cpu(_rand((b * max(area_lights, 1),), g))).reshape(b, max(area_lights, 1), 3)
    lamp_col = lamp_col[:, :area_lights]
    # Scale each lamp so that it delivers lamp_ratio · sky_flat at the patch centre.
    d2 = (pos**2).sum(-1).reshape(b, area_lights, 4)
    cos = (pos[..., 2] / pos.norm(dim=-1)).reshape(b, area_lights, 4)
    per_unit = (cos / d2).sum(-1) / 4
    lamp_i = (lamp_ratio * sky_flat[:, None] / per_unit.clamp_min(1e-6))[..., None] * lamp_col / 4
    lamp_i = lamp_i[:, :, None, :].expand(-1, -1, 4, -1).reshape(b, n_pts, 3)

    # Normalise the total irradiance on the flat patch.
    flat = sky_flat * (1 + sun_ratio + lamp_ratio.sum(-1))
    if irradiance is None:
        target = torch.exp(DEFAULT_FLASH_SPREAD.log_irradiance_mean + 0.4 * cpu(_randn((b,), g)))
    else:
        target = _batched(irradiance, b, 1, torch.device("cpu"))
    k = (target / flat)[:, None, None]

    fov = _batched(fov_deg, b, 1, torch.device("cpu"))
    cam = torch.cat([cpu(_randn((b, 2), g)) * 0.03, camera_distance(fov)[:, None]], 1)
    axis = torch.zeros(b, n_pts, 3)
    axis[..., 2] = -1.0
    scene = Scene(
        camera=cam,
        light_pos=pos,
        light_intensity=lamp_i * k,
        light_axis=axis,
        light_exponent=torch.zeros(b, n_pts),
        dir_direction=torch.cat([sky_dir, sun_dir[:, None]], 1),
        dir_irradiance=torch.cat([sky_irr, sun_irr[:, None]], 1) * k,
    )
    return scene.to(dev)


def sample_scenes(
    batch: int,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    natural_fraction: float = 0.0,
    spread: FlashSpread = DEFAULT_FLASH_SPREAD,
    placement: TilePlacement | Mapping[str, object] | None = None,
) -> Scene:
    """Random training scenes: flash scenes over ``spread``, natural ones with ``natural_fraction``.

    Deterministic for a generator state (draws happen on the generator's device, results are moved
    to ``device``). Items keep their order; light lists are padded with unused slots. With a
    ``placement`` the flash scenes light the crop as a tile of a larger photo (the ``tile`` scene of
    :func:`sample_tile_scenes`); ``None`` draws exactly the scenes drawn before placement existed.
    """
    return sample_tile_scenes(batch, generator=generator, device=device, natural_fraction=natural_fraction,
                              spread=spread, placement=placement).tile


def sample_tile_scenes(
    batch: int,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    natural_fraction: float = 0.0,
    spread: FlashSpread = DEFAULT_FLASH_SPREAD,
    placement: TilePlacement | Mapping[str, object] | None = None,
) -> TileScenes:
    """:func:`sample_scenes` with the photo each crop is a tile of (see :class:`TilePlacement`).

    Naturally lit items have no phone light to place: they keep their scene (scale 1, offset 0),
    as do all items without ``placement``.
    """
    if not 0.0 <= natural_fraction <= 1.0:
        raise ValueError(f"natural_fraction must be in [0, 1], got {natural_fraction}")
    placement = TilePlacement.coerce(placement)
    dev = torch.device(device) if device is not None else torch.device("cpu")
    is_natural = (_rand((batch,), generator) < natural_fraction).cpu()
    photo, scale, offset = _random_flash(batch, generator, spread, torch.device("cpu"), placement)
    if bool(is_natural.any()):
        natural = natural_scene(batch, generator=generator, fov_deg=spread.fov_range_deg[0]
                                + (spread.fov_range_deg[1] - spread.fov_range_deg[0]) * _rand((batch,), generator).cpu())
        if bool(is_natural.all()):
            photo = natural
        else:
            idx = torch.arange(batch) + batch * is_natural.long()
            photo = concat_scenes([photo, natural]).select(idx)
        scale = torch.where(is_natural, 1.0, scale)
        offset = torch.where(is_natural[:, None], 0.0, offset)
    tile = photo if placement is None else place_scene(photo, scale, offset)
    return TileScenes(tile=tile.to(dev), photo=photo.to(dev), scale=scale.to(dev), offset=offset.to(dev))


def relighting_scenes(
    batch: int,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    spread: FlashSpread = DEFAULT_FLASH_SPREAD,
) -> Scene:
    """Scenes for the rendering loss: the camera above the centre, one white point light anywhere.

    The light is drawn uniformly over ``x, y`` in [-1.5, 1.5] (the patch spans [-1, 1]) at height
    0.5-3, so most renders light the patch obliquely and show its relief, unlike a flash at the
    camera. Its intensity gives the irradiance of ``spread``'s flashes at the patch centre,
    ``ln(I / |p|²) ~ N(mean, std)``. One light per scene: cheap to render and differentiate.
    """
    g = generator
    dev = torch.device(device) if device is not None else torch.device("cpu")
    b = batch
    pos = torch.cat([_rand((b, 2), g).cpu() * 3.0 - 1.5, 0.5 + 2.5 * _rand((b, 1), g).cpu()], 1)
    fov = torch.full((b,), float(DEFAULT_FOV_DEG))
    cam = torch.cat([torch.zeros(b, 2), camera_distance(fov)[:, None]], 1)
    log_e = spread.log_irradiance_mean + spread.log_irradiance_std * _randn((b,), g).cpu()
    intensity = torch.exp(log_e) * (pos**2).sum(1)
    return flash_scene(b, fov_deg=fov, light_offset=pos - cam, intensity=intensity).to(dev)


#: Named scene factories (``surfacenet render`` and configs pick them by name).
SCENES: dict[str, Callable[..., Scene]] = {
    "flash": flash_scene,
    "natural": natural_scene,
    "paper_eval": paper_eval_scenes,
}


def make_scene(name: str, **kwargs: object) -> Scene:
    """Build the scene ``name`` from :data:`SCENES`; raises ``ValueError`` listing the valid names."""
    try:
        factory = SCENES[name]
    except KeyError:
        raise ValueError(f"unknown scene {name!r}; valid scenes: {', '.join(SCENES)}") from None
    return factory(**kwargs)


def flash_position(scene: Scene) -> torch.Tensor:
    """``(B, 3)`` the flash's position: the intensity-weighted mean of the scene's point lights
    (a disc flash's centre). Meaningful for flash scenes only."""
    w = scene.light_intensity.sum(-1, keepdim=True)
    return (scene.light_pos * w).sum(1) / w.sum(1).clamp_min(1e-12)


def light_offset_channels(
    scene: Scene,
    height: int,
    width: int,
    *,
    known: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    position_std: float = 0.0,
    height_std: float = 0.0,
) -> torch.Tensor:
    """The generator's light-offset input channels for crops rendered under flash scenes.

    The training side of :func:`surfacenet_cli.light.light_channels`: for the flash at ``L``
    (:func:`flash_position`, crop units) and the pixel centre ``p`` (``x = -1 + (2j + 1) / W``,
    ``y = 1 - (2i + 1) / H``), channel 0 is ``(L_x - p_x) / L_z``, channel 1 ``(L_y - p_y) / L_z``
    (tangents of the direction to the light, x right, y up) and channel 2 is 1. Items where
    ``known`` is False get zeros ("light unknown", the input of naturally lit photos).

    ``position_std`` and ``height_std`` stand in for the error of capture's estimate
    (:func:`surfacenet_cli.light.estimate_flash`): the foot point moves by ``N(0, position_std)``
    times the height in x and y, the height is multiplied by ``exp(N(0, height_std))``; three
    normal draws per item from ``generator`` (on the CPU), made whether or not the stds are 0.

    Shape: ``(B, 3, height, width)`` float32 on the scene's device.
    """
    b, dev = scene.batch_size, scene.device
    pos = flash_position(scene).float().cpu()
    noise = _randn((b, 3), generator).cpu()
    lz = pos[:, 2] * torch.exp(noise[:, 2] * height_std)
    lxy = pos[:, :2] + noise[:, :2] * position_std * pos[:, 2:3]
    xs = -1 + (2 * torch.arange(width, dtype=torch.float32) + 1) / width
    ys = 1 - (2 * torch.arange(height, dtype=torch.float32) + 1) / height
    cx = (lxy[:, 0, None] - xs[None]) / lz[:, None]
    cy = (lxy[:, 1, None] - ys[None]) / lz[:, None]
    out = torch.stack([cx[:, None, :].expand(b, height, width), cy[:, :, None].expand(b, height, width),
                       torch.ones(b, height, width)], 1)
    if known is not None:
        out = out * known.cpu().float()[:, None, None, None]
    return out.to(dev)
