"""The coarse-to-fine fit of the maps, the flash's power and the exposures to rectified flash photos.

Model: photo ``k``'s linear value at a pixel is ``P · e_k · L_k(maps)``, with ``L_k`` the renderer's
radiance under a unit flash at ``lights[k]`` seen from ``cameras[k]``, ``P`` the flash's power and
``e_k`` the photo's exposure (``Σ log e_k`` is not fixed: the exposure prior holds them near 1
where ``exposure_weight > 0``). Without paper samples the level of the albedos against ``P`` is
not observable (doubling both albedos and halving ``P`` gives the same photos): ``P`` is then held
at the gain that fits the start (or the level search's choice), so the maps keep the start's level;
a single photo's exposure is held too. With paper samples of known albedo it is observed and fitted.

Loop: levels from ``settings.coarsest`` pixels on the long side, doubling up to the maps' size. At
each level the photos are area-averaged (:func:`.observations.downsample_observations`), the start
too, and Adam runs on the per-map corrections (:class:`.parameters.OffsetField`, initialised from
the coarser level's) and the gains. The photo loss is accumulated over chunks of at most
``settings.chunk_pixels`` pixels (a photo, or a band of its rows), so memory does not grow with the
number of photos. After the first level, a photo whose residual is far above the others' is left
out, and that level is run again without it.

Deterministic: no random draws; the same inputs and settings give the same maps (on one machine).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import torch
import torch.nn.functional as F

from ..conventions import CHANNEL_SLICES, MAP_NAMES
from ..rendering.point_light import render_point_light
from ..rendering.render import surface_points
from . import priors
from .closed_form import solve_diffuse
from .initial import GlobalStart, global_start
from .observations import Observations, downsample_observations
from .parameters import OffsetField, encode
from .settings import FitSettings

__all__ = ["FitResult", "level_sizes", "downsample_maps", "render_photos", "fit_gains", "fit_maps"]

#: A metal hypothesis must beat the others' objective by this share to win the race (see fit_maps).
METAL_MARGIN = 0.1
#: progress(done, total, loss): called after every Adam step.
Progress = Callable[[int, int, float], None]


@dataclass(frozen=True)
class FitResult:
    """What a fit found.

    Attributes:
        maps: ``(1, 10, H, W)`` float32 fitted maps (conventions).
        light_power: ``P``, the flash's radiant intensity in patch units (see the module docstring).
        exposures: ``e_k`` per photo (1.0 for photos left out).
        rmse_start: per photo, the sRGB RMSE of the start maps re-rendered (with their best gains).
        rmse_fit: per photo, the same for the fitted maps (left-out photos included: their residual
            says why).
        excluded: per photo, whether it was left out of the fit.
        iterations: Adam steps run, all levels together.
        levels: the levels' sizes ``(h, w)``.
        seconds: wall time.
        search: what the global search chose (:mod:`.initial`), if it ran.
    """

    maps: torch.Tensor
    light_power: float
    exposures: list[float]
    rmse_start: list[float]
    rmse_fit: list[float]
    excluded: list[bool]
    iterations: int
    levels: list[tuple[int, int]] = field(default_factory=list)
    seconds: float = 0.0
    search: GlobalStart | None = None


def level_sizes(size: tuple[int, int], coarsest: int) -> list[tuple[int, int]]:
    """Sizes of the pyramid, coarsest first: halvings of ``size`` while the long side stays ≥ ``coarsest``."""
    h, w = size
    out = [(h, w)]
    while max(h, w) // 2 >= coarsest and min(h, w) // 2 >= 1:
        h, w = max(1, round(h / 2)), max(1, round(w / 2))
        out.append((h, w))
    return out[::-1]


def downsample_maps(maps: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Area-average ``(B, 10, H, W)`` maps to ``size``; normals renormalised."""
    if tuple(maps.shape[-2:]) == tuple(size):
        return maps
    out = F.adaptive_avg_pool2d(maps, size)
    sl = CHANNEL_SLICES["normal"]
    out[:, sl] = F.normalize(out[:, sl], dim=1)
    return out


def _bands(photos: int, h: int, w: int, budget: int) -> list[tuple[int, int]]:
    """Row bands ``(start, stop)`` such that ``photos`` photos of a band hold at most ``budget`` pixels (one row at least)."""
    rows = max(1, budget // max(1, w * photos))
    return [(r, min(h, r + rows)) for r in range(0, h, rows)]


def render_photos(maps: torch.Tensor, obs: Observations, gains: torch.Tensor, *, budget: int = 1 << 21,
                  photos: list[int] | None = None) -> torch.Tensor:
    """``(K, 3, H, W)`` linear predicted photos ``gain_k · L_k(maps)``, clipped to [0, 1], without gradients.

    ``maps``: ``(1, 10, H, W)``; ``gains``: ``(K,)``; ``photos``: which of them (all by default).
    """
    k_all = list(range(obs.count)) if photos is None else photos
    h, w = maps.shape[-2:]
    pts = surface_points(h, w)[:2]
    idx = torch.as_tensor(k_all, dtype=torch.long)
    cams, lights, g = obs.cameras[idx], obs.lights[idx], gains[idx].reshape(-1, 1, 1, 1)
    out = torch.empty(len(k_all), 3, h, w)
    with torch.no_grad():
        for r0, r1 in _bands(len(k_all), h, w, budget):
            rad = render_point_light(maps[:, :, r0:r1], cams, lights, pts[:, r0:r1])
            out[:, :, r0:r1] = (rad * g).clamp(0.0, 1.0)
    return out


def fit_gains(maps: torch.Tensor, obs: Observations, *, budget: int = 1 << 21) -> torch.Tensor:
    """``(K,)`` the gain per photo that best matches ``maps`` re-rendered to it: the median ratio of photo to
    render over its valid pixels, or, with paper samples, their least-squares gain (known albedo, no gloss)."""
    h, w = maps.shape[-2:]
    with torch.no_grad():
        if obs.paper is not None:
            paper = obs.paper
            white = _paper_maps(paper.points.shape[-1], paper.albedo)
            rad = render_point_light(white, obs.cameras, obs.lights, paper.points)
            num = (rad * paper.values * paper.valid).sum((1, 2, 3))
            den = (rad * rad * paper.valid).sum((1, 2, 3))
        else:
            # The median ratio of photo to render, not least squares: a glossy highlight (often wrong in
            # a start's maps) would dominate a sum of squares and set every other pixel's level.
            pts = surface_points(h, w)[:2]
            stride = max(1, int((h * w / 250_000) ** 0.5))
            ratios: list[list[torch.Tensor]] = [[] for _ in range(obs.count)]
            for r0, r1 in _bands(obs.count, h, w, budget):
                rad = render_point_light(maps[:, :, r0:r1], obs.cameras, obs.lights, pts[:, r0:r1])
                y = obs.photos[:, :, r0:r1]
                use = (obs.valid[:, :, r0:r1] > 0) & (rad > 1e-6) & (y > 1e-4)
                ratio = y / rad.clamp_min(1e-6)
                for k in range(obs.count):
                    ratios[k].append(ratio[k][use[k].expand_as(ratio[k])][::stride])
            values = [torch.cat(r) for r in ratios]
            num = torch.stack([v.median() if v.numel() else torch.tensor(1.0) for v in values]).double()
            den = torch.ones_like(num)
        gains = torch.where(den > 0, num / den.clamp_min(1e-30), torch.ones_like(num)).float()
    return gains.clamp_min(1e-8)


def _paper_maps(m: int, albedo: float) -> torch.Tensor:
    """``(1, 10, 1, m)`` a Lambertian white of ``albedo`` (specular 0, flat)."""
    white = torch.zeros(1, 10, 1, m)
    white[:, CHANNEL_SLICES["diffuse"]] = albedo
    white[:, CHANNEL_SLICES["normal"].start + 2] = 1.0
    white[:, CHANNEL_SLICES["roughness"]] = 1.0
    return white


class _Gains(torch.nn.Module):
    """``log P`` and ``log e_k``."""

    def __init__(self, initial: torch.Tensor) -> None:
        super().__init__()
        logs = torch.log(initial.clamp_min(1e-8))
        self.log_power = torch.nn.Parameter(logs.mean().reshape(()).clone())
        self.log_exposure = torch.nn.Parameter((logs - logs.mean()).clone())

    def gains(self) -> torch.Tensor:
        return torch.exp(self.log_power + self.log_exposure)


def _photo_scores(maps: torch.Tensor, obs: Observations, srgb: torch.Tensor, gains: torch.Tensor,
                  budget: int) -> tuple[list[float], list[float], list[float]]:
    """Per photo: the sRGB RMSE, the photo loss's sum and its count (:func:`.priors.photo_loss`), rendered a
    band at a time (no photo-sized stack of renders)."""
    h, w = maps.shape[-2:]
    pts = surface_points(h, w)[:2]
    rmse, sums, counts = [], [], []
    with torch.no_grad():
        for k in range(obs.count):
            sq = total = count = 0.0
            for r0, r1 in _bands(1, h, w, budget):
                rad = render_point_light(maps[:, :, r0:r1], obs.cameras[k:k + 1], obs.lights[k:k + 1], pts[:, r0:r1])
                pred = (rad * gains[k]).clamp(0.0, 1.0)
                target, valid = srgb[k:k + 1, :, r0:r1], obs.valid[k:k + 1, :, r0:r1]
                sq += float((((priors._srgb(pred) - target) ** 2) * valid).sum())
                part, n = priors.photo_loss(pred, target, valid)
                total += float(part)
                count += float(n)
            rmse.append((sq / max(count, 1.0)) ** 0.5)
            sums.append(total)
            counts.append(count)
    return rmse, sums, counts


def _residuals(maps: torch.Tensor, obs: Observations, srgb: torch.Tensor, gains: torch.Tensor,
               budget: int) -> list[float]:
    return _photo_scores(maps, obs, srgb, gains, budget)[0]


def _outliers(rmse: list[float], active: list[int], ratio: float, floor: float) -> list[int]:
    """Photos of ``active`` whose residual is ``ratio`` times the median of the others' and ``floor`` above it."""
    if ratio <= 0 or len(active) < 3:
        return []
    out = []
    for k in active:
        others = sorted(rmse[j] for j in active if j != k)
        median = others[len(others) // 2] if len(others) % 2 else 0.5 * (others[len(others) // 2 - 1] + others[len(others) // 2])
        if rmse[k] > ratio * median and rmse[k] > median + floor:
            out.append(k)
    # Never leave fewer than two photos.
    return out if len(active) - len(out) >= 2 else []


def _prior(maps: torch.Tensor, start: torch.Tensor, field_: OffsetField, gains: _Gains, settings: FitSettings,
           active: list[int]) -> torch.Tensor:
    """The weighted priors (:mod:`.priors`) of one level's maps and field."""
    prior = maps.new_zeros(())
    for name in MAP_NAMES:
        weight = settings.start_weight.get(name, 0.0)
        if weight > 0:
            prior = prior + weight * priors.start_prior(maps, start, name)
        weight = settings.smooth_weight.get(name, 0.0)
        if weight > 0 and name in field_.offsets:
            prior = prior + weight * priors.smoothness(field_.offsets[name])
    if settings.exposure_weight > 0:
        prior = prior + settings.exposure_weight * priors.exposure_prior(gains.log_exposure[active])
    return prior


def _run_level(field_: OffsetField, gains: _Gains, start: torch.Tensor, obs: Observations, srgb: torch.Tensor,
               settings: FitSettings, iterations: int, active: list[int], progress: Callable[[float], None]) -> None:
    """Adam on one level (in place)."""
    groups = [{"params": [p], "lr": settings.lr.get(name, 0.05)} for name, p in field_.offsets.items()]
    # The gauge: without paper samples the albedos' level against the flash's power is not observed (see
    # the module docstring), so the power stays where the start's (or the search's) maps put it, and with
    # one photo its exposure too; otherwise Adam would wander along that direction.
    free = [gains.log_exposure] if len(active) > 1 else []
    if obs.paper is not None:
        free.append(gains.log_power)
    if free:
        groups.append({"params": free, "lr": settings.lr.get("gain", 0.05)})
    opt = torch.optim.Adam(groups)
    enc = encode(start)
    h, w = obs.size
    pts = surface_points(h, w)[:2]
    idx = torch.as_tensor(active, dtype=torch.long)
    if active == list(range(obs.count)):
        # Views, not copies: at 2048² the photos' sRGB and validity are hundreds of MB.
        cams, lights, photo_srgb, valid = obs.cameras, obs.lights, srgb, obs.valid
    else:
        cams, lights, photo_srgb, valid = obs.cameras[idx], obs.lights[idx], srgb[idx], obs.valid[idx]
    bands = _bands(len(active), h, w, settings.chunk_pixels)
    count = float(valid.sum() * 3)
    paper = obs.paper
    paper_maps = None if paper is None else _paper_maps(paper.points.shape[-1], paper.albedo)
    paper_count = 0.0 if paper is None else float(sum(paper.valid[k].sum() for k in active) * 3)
    for _ in range(iterations):
        opt.zero_grad(set_to_none=True)
        maps = field_.maps(enc)
        g = gains.gains()
        g_active = g[idx].reshape(-1, 1, 1, 1)
        total = 0.0
        # One leaf per band: a gradient into a slice of one big leaf would cost a map-sized
        # zero-fill and add per band.
        grads = []
        for r0, r1 in bands:
            band = maps[:, :, r0:r1].detach().requires_grad_(True)
            rad = render_point_light(band, cams, lights, pts[:, r0:r1])
            part, _ = priors.photo_loss(rad * g_active, photo_srgb[:, :, r0:r1], valid[:, :, r0:r1])
            part = part / max(count, 1.0)
            part.backward(retain_graph=True)
            grads.append(band.grad)
            total += float(part.detach())
        prior = _prior(maps, start, field_, gains, settings, active)
        if paper is not None and paper_count > 0:
            rad = render_point_light(paper_maps, cams, lights, paper.points)
            part, _ = priors.photo_loss(rad * g_active, _srgb_of(paper.values[idx]), paper.valid[idx])
            prior = prior + part / paper_count
        (maps * torch.cat(grads, 2)).sum().add(prior).backward()
        opt.step()
        progress(total + float(prior.detach()))


def _srgb_of(x: torch.Tensor) -> torch.Tensor:
    from ..rendering.photo import linear_to_srgb

    return linear_to_srgb(x.clamp(0.0, 1.0))


@dataclass
class _State:
    """One hypothesis being fitted: its start, gains, photos in use, and the field of its last level."""

    start: torch.Tensor
    gains: _Gains
    active: list[int]
    excluded: list[bool]
    field: OffsetField | None = None
    loss: float = float("inf")
    metal: bool = False


def _run_levels(state: _State, obs: Observations, sizes: list[tuple[int, int]], plan: list[int], first: int,
                stop: int, settings: FitSettings, step: Callable[[float], None], initial: torch.Tensor,
                srgb_full: torch.Tensor) -> None:
    """Levels ``first`` to ``stop - 1`` on ``state`` (in place); ``state.loss``: the photo loss after the last one."""
    level = first
    while level < stop:
        size = sizes[level]
        obs_l = downsample_observations(obs, size)
        start_l = downsample_maps(state.start, size)
        srgb = srgb_full if tuple(size) == obs.size else _srgb_of(obs_l.photos)
        caps = dict(settings.caps)
        if level < settings.normal_first_level and level < len(sizes) - 1:
            caps["normal"] = 0  # the levels first: normals that move early explain a highlight with relief
        previous = state.field
        current = OffsetField(size, caps, previous=previous, normal_as_height=settings.normal_as_height)
        _run_level(current, state.gains, start_l, obs_l, srgb, settings, plan[level], state.active, step)
        state.field = current
        if level > 0 and level >= settings.normal_first_level + 1:
            level += 1
            continue  # past the race: nothing is scored (the finest levels are the costly ones)
        with torch.no_grad():
            maps = current.maps(encode(start_l)).detach()
            rmse, sums, counts = _photo_scores(maps, obs_l, srgb, state.gains.gains().detach(), settings.chunk_pixels)
        if level == 0:
            drop = _outliers(rmse, state.active, settings.outlier_ratio, settings.outlier_floor)
            if drop:
                for k in drop:
                    state.excluded[k] = True
                state.active = [k for k in state.active if k not in drop]
                state.gains = _Gains(initial)  # the first level again, without them
                state.field = previous
                continue
        with torch.no_grad():
            # The objective the level minimised: photo loss and priors (a race is won on both).
            prior = _prior(maps, start_l, current, state.gains, settings, state.active)
        photo = sum(sums[k] for k in state.active) / max(sum(counts[k] for k in state.active), 1.0)
        state.loss = photo + float(prior)
        level += 1


def fit_maps(obs: Observations, start: torch.Tensor, settings: FitSettings, *,
             progress: Progress | None = None) -> FitResult:
    """Fit maps, flash power and exposures to ``obs``, from ``start``.

    Args:
        obs: rectified photos, validity, cameras and lights (:class:`.observations.Observations`).
        start: ``(1, 10, H, W)`` maps at the photos' size (the network's, usually).
        settings: :func:`.settings.settings_for` the number of photos, or custom.
        progress: called with ``(done, total, loss)`` after every step.

    Returns:
        A :class:`FitResult`.
    """
    t0 = time.perf_counter()
    if start.dim() != 4 or start.shape[0] != 1 or tuple(start.shape[-2:]) != obs.size:
        raise ValueError(f"start must be (1, 10, {obs.size[0]}, {obs.size[1]}), got {tuple(start.shape)}")
    start = start.float()
    srgb_full = _srgb_of(obs.photos)
    sizes = level_sizes(obs.size, settings.coarsest)
    finest = sizes[-1]
    # Levels above max_fit_side are not iterated: the diffuse is solved there in closed form.
    sizes = [s for s in sizes if max(s) <= settings.max_fit_side] or sizes[:1]
    plan = [max(settings.min_iterations, round(settings.iterations * settings.decay ** i)) for i in range(len(sizes))]
    total_steps = sum(plan)
    done = 0

    def step(loss: float) -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, max(total_steps, done), loss)

    initial = fit_gains(start, obs, budget=settings.chunk_pixels)
    # The start's residual with its own best gains (not the paper's): how well the start alone re-renders.
    own = initial if obs.paper is None else fit_gains(start, replace(obs, paper=None), budget=settings.chunk_pixels)
    rmse_start = _residuals(start, obs, srgb_full, own, settings.chunk_pixels)
    hypotheses = [_State(start, _Gains(initial), list(range(obs.count)), [False] * obs.count)]
    search = None
    if settings.global_search:
        coarse = downsample_observations(obs, sizes[0])
        # One photo: its gain stays the start's (the level gauge; see the module docstring).
        search = global_start(start, downsample_maps(start, sizes[0]), coarse, initial,
                              fixed_gains=obs.paper is not None or obs.count == 1)
        if search.roughness is None and search.specular is None:
            pass
        elif settings.caps.get("normal", 0) <= 0:
            # Nothing to race for when the normals stay the start's (one photo): the search decides.
            hypotheses = [_State(search.maps, _Gains(search.gains), list(range(obs.count)), [False] * obs.count)]
        else:
            # The searched levels race the start's through the coarse levels, normals free: a glossy
            # bumpy material seen with the start's (flat) normals can look like a rough metal.
            hypotheses.insert(0, _State(search.maps, _Gains(search.gains), list(range(obs.count)),
                                        [False] * obs.count, metal=search.is_metal))
            if search.alternative is not None:
                alt = search.alternative
                hypotheses.insert(1, _State(alt.maps, _Gains(alt.gains), list(range(obs.count)), [False] * obs.count))
    race = min(len(sizes), max(1, settings.normal_first_level + 1))
    total_steps += (len(hypotheses) - 1) * sum(plan[:race])
    for state in hypotheses:
        _run_levels(state, obs, sizes, plan, 0, race, settings, step, initial, srgb_full)
    # Without an exposure reference a black glossy dielectric and a dark metal differ only by the gain
    # (F0 0.04 at 12x the gain of F0 0.5): a metal must win by a margin (Occam).
    state = min(hypotheses, key=lambda st: st.loss * (1.0 + METAL_MARGIN * st.metal))
    if search is not None and state is not hypotheses[0]:
        search = replace(search, kept=False)
    _run_levels(state, obs, sizes, plan, race, len(sizes), settings, step, initial, srgb_full)
    start, gains, excluded, field_ = state.start, state.gains, state.excluded, state.field
    assert field_ is not None
    with torch.no_grad():
        if tuple(field_.size) != tuple(finest):
            field_ = OffsetField(finest, settings.caps, previous=field_, normal_as_height=settings.normal_as_height)
        maps = field_.maps(encode(start)).detach()
        g = gains.gains().detach()
        if tuple(sizes[-1]) != tuple(finest):
            idx = [k for k in range(obs.count) if not excluded[k]]
            maps[:, CHANNEL_SLICES["diffuse"]] = solve_diffuse(maps, obs.select(idx), g[idx],
                                                               budget=settings.chunk_pixels)
        # Left-out photos get their own best gain: their residual then says how far off they are.
        for k in range(obs.count):
            if excluded[k]:
                g[k] = fit_gains(maps, obs.select([k]), budget=settings.chunk_pixels)[0]
    rmse_fit = _residuals(maps, obs, srgb_full, g, settings.chunk_pixels)
    power = float(torch.exp(gains.log_power.detach()))
    exposures = [float(g[k]) / power for k in range(obs.count)]
    return FitResult(maps=maps, light_power=power, exposures=exposures, rmse_start=rmse_start, rmse_fit=rmse_fit,
                     excluded=excluded, iterations=done, levels=sizes, seconds=time.perf_counter() - t0,
                     search=search)
