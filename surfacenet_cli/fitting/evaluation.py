"""``make eval``'s photo-set part: validation materials shot as photo sets, fitted, and relit under held-back flashes.

Per material (its true maps ``(1, 10, S, S)``), seeded by its name, two parts:

**Sets.** ``given + held`` phone poses over a material window (:func:`.synthetic.draw_poses`: a
12 cm window from 30-48 cm, the first pose the most frontal) and rectified flash photos from each
(:func:`.synthetic.shoot_rectified`: exposure locked, sensor noise, 8-bit sRGB). Methods: ``set``
(``capture-set``'s fit of the ``given`` photos with their true cameras and flashes, as
``cameras.json`` gives them, from the network's maps of the frontal photo), ``network`` (the network
alone on the frontal photo, capture's path) and ``trivial`` (the frontal photo as diffuse, a flat
normal, roughness 0.5, F0 0.04).

**Single photos.** One photo as ``surfacenet capture`` expects it: the material filling the frame
of a phone held 0.6-0.9 photo widths above (a 69° lens), the flash beside the lens, and ``held``
other flash photos from such poses. Methods: ``refine`` (``capture --refine``: the flash from
capture's estimate), ``network`` and ``trivial`` on that photo.

Metrics: each map's RMSE against the truth (:func:`surfacenet_cli.training.metrics.map_rmse`:
normals as ``(n + 1) / 2``), and the **relighting** RMSE: the maps rendered under the held-back
flashes against those photos (sRGB, clipped to [0, 1], every pixel). Every method's gain (exposure
times flash power) is the one that best re-renders the photos it was given (sRGB RMSE, under their
true flashes: the set's all its photos, a single-photo method its photo), so methods are judged on
their maps, not on their light estimates. ``rerender``: that RMSE on the photos given.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from ..conventions import MAP_NAMES
from ..rendering.photo import linear_to_srgb
from . import fit as FT
from . import synthetic as S
from .settings import settings_for

__all__ = ["METHODS", "SET_METHODS", "SINGLE_METHODS", "SetEvalRow", "SetEvalReport", "fit_gain_srgb",
           "single_photo_poses", "evaluate_photo_sets", "format_photo_set_table"]

#: Methods of the set part, then of the single-photo part (see the module docstring).
SET_METHODS = ("set", "set_network", "set_trivial")
SINGLE_METHODS = ("refine", "network", "trivial")
METHODS = (*SET_METHODS, *SINGLE_METHODS)
_METRICS = (*MAP_NAMES, "relit", "rerender")


@dataclass(frozen=True)
class SetEvalRow:
    """One material: ``{method: {metric: value}}`` and the fit's time."""

    name: str
    group: str
    values: dict[str, dict[str, float]]
    seconds: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class SetEvalReport:
    """All materials; means per group and overall (:meth:`means`)."""

    rows: list[SetEvalRow]
    given: int
    held: int
    size: int

    def means(self, group: str | None = None) -> dict[str, dict[str, float]]:
        rows = [r for r in self.rows if group is None or r.group == group]
        return {m: {k: float(np.mean([r.values[m][k] for r in rows])) for k in _METRICS} for m in METHODS} if rows else {}

    def to_json(self) -> dict:
        groups = sorted({r.group for r in self.rows})
        return {"given": self.given, "held": self.held, "size": self.size,
                "protocol": "rectified flash photos (exposure locked, noise, 8-bit); gains fitted to the frontal "
                            "photo under its true flash; relit: held-back flashes, sRGB RMSE",
                "means": {"all": self.means(), **{g: self.means(g) for g in groups}},
                "rows": [{"name": r.name, "group": r.group, "values": r.values, "seconds": r.seconds}
                         for r in self.rows]}


def _seed(name: str, seed: int) -> int:
    return (seed * 1_000_003 + zlib.crc32(f"photo-set:{name}".encode())) % (2**62)


def _relit(maps: torch.Tensor, obs, gain: float) -> float:
    pred = FT.render_photos(maps, obs, torch.full((obs.count,), gain))
    return float(torch.sqrt(((linear_to_srgb(pred) - linear_to_srgb(obs.photos)) ** 2).mean()))


def _estimated_light(photo_linear: np.ndarray) -> torch.Tensor | None:
    """The frontal photo's flash as capture's estimate finds it, in patch units (``None``: none found)."""
    from ..light import estimate_flash
    from ..refine import MIN_FLASH_CONFIDENCE

    flash = estimate_flash(photo_linear, min_confidence=MIN_FLASH_CONFIDENCE)
    if flash is None:
        return None
    h, w = photo_linear.shape[:2]
    pitch = 2.0 / max(h, w)
    return torch.tensor([[(flash.x - w / 2) * pitch, -(flash.y - h / 2) * pitch, flash.height * pitch]])


def fit_gain_srgb(maps: torch.Tensor, obs) -> float:
    """The one gain that re-renders ``obs``'s photos best in sRGB RMSE (a grid over ±6 in log gain around the
    median ratio of photo to radiance, then golden-section search; every pixel, clipped as a sensor clips)."""
    with torch.no_grad():
        raw = FT.render_photos(maps, obs, torch.full((obs.count,), 1e-3)) * 1e3  # radiance, unclipped up to 1000
        target = linear_to_srgb(obs.photos)
        # The median per-pixel ratio, not least squares: a glossy highlight would dominate a sum of squares.
        usable = (raw > 1e-6) & (obs.photos > 1e-4)
        ratios = (obs.photos / raw.clamp_min(1e-6))[usable]
        ls = float(ratios.median()) if ratios.numel() else 1.0

        def cost(log_g: float) -> float:
            return float(((linear_to_srgb((raw * np.exp(log_g)).clamp(0, 1)) - target) ** 2).mean())

        centre = np.log(max(ls, 1e-8))
        grid = centre + np.linspace(-6.0, 6.0, 49)
        best = int(np.argmin([cost(v) for v in grid]))
        lo, hi = grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)]
        ratio = (np.sqrt(5) - 1) / 2
        a, b = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
        fa, fb = cost(a), cost(b)
        for _ in range(40):
            if fa < fb:
                hi, b, fb = b, a, fa
                a = hi - ratio * (hi - lo)
                fa = cost(a)
            else:
                lo, a, fa = a, b, fb
                b = lo + ratio * (hi - lo)
                fb = cost(b)
        return float(np.exp((lo + hi) / 2))


def _scores(maps: torch.Tensor, truth: torch.Tensor, seen, held) -> dict[str, float]:
    from ..training import metrics as M

    gain = fit_gain_srgb(maps, seen)
    errors = {k: float(v) for k, v in M.map_rmse(maps, truth).items()}
    return {**errors, "relit": _relit(maps, held, gain), "rerender": _relit(maps, seen, gain)}


def single_photo_poses(count: int, *, generator: torch.Generator) -> S.Poses:
    """Poses of photos framed as ``capture`` expects: the material fills the frame of a 69° lens 0.6-0.9 photo
    widths above (1.2-1.8 patch units), within 0.3 of its height of the centre; flash 0.05 beside the lens."""
    return S.draw_poses(count, generator=generator, height_range=(1.2, 1.8), tilt=0.3, flash_offset=0.05)


def evaluate_photo_sets(materials: Sequence[tuple[str, str, torch.Tensor]], network: Callable[[np.ndarray], torch.Tensor],
                        *, given: int = 5, held: int = 4, seed: int = 0,
                        on_item: Callable[[int, int], None] | None = None) -> SetEvalReport:
    """Evaluate the methods of the module docstring.

    Args:
        materials: ``(name, group, maps (1, 10, S, S))`` each.
        network: the network on an ``(S, S, 3)`` sRGB photo -> ``(1, 10, S, S)`` maps (capture's path).
        given, held: photos fitted, photos held back.
        on_item: progress ``(done, total)``.
    """
    from ..training import metrics as M

    rows = []
    size = 0
    for i, (name, group, truth) in enumerate(materials):
        size = truth.shape[-1]
        g = torch.Generator().manual_seed(_seed(name, seed))
        poses = S.draw_poses(given + held, generator=g)
        photos, _ = S.shoot_rectified(truth, poses, generator=g)
        obs_all = S.observations_from_photos(photos, poses)
        obs = obs_all.select(list(range(given)))
        held_obs = obs_all.select(list(range(given, given + held)))
        frontal = obs_all.select([0])
        net = network(np.ascontiguousarray(photos[0].permute(1, 2, 0).numpy()))
        seconds: dict[str, float] = {}
        result = FT.fit_maps(obs, net, settings_for(given))
        seconds["set"] = result.seconds
        values: dict[str, dict[str, float]] = {
            "set": _scores(result.maps, truth, obs, held_obs),
            "set_network": _scores(net, truth, frontal, held_obs),
            "set_trivial": _scores(M.trivial_baseline(photos[0:1]), truth, frontal, held_obs),
        }
        # Single photos framed as capture expects them.
        single_poses = single_photo_poses(1 + held, generator=g)
        shots, _ = S.shoot_rectified(truth, single_poses, generator=g)
        single_all = S.observations_from_photos(shots, single_poses)
        single, single_held = single_all.select([0]), single_all.select(list(range(1, 1 + held)))
        photo = np.ascontiguousarray(shots[0].permute(1, 2, 0).numpy())
        single_net = network(photo)
        light = _estimated_light(single.photos[0].permute(1, 2, 0).numpy())
        if light is None:
            refined = single_net  # no flash found: --refine refuses the photo; the network's maps stand
            seconds["refine"] = 0.0
        else:
            r = FT.fit_maps(replace(single, cameras=light.clone(), lights=light.clone()), single_net, settings_for(1))
            refined, seconds["refine"] = r.maps, r.seconds
        values["refine"] = _scores(refined, truth, single, single_held)
        values["network"] = _scores(single_net, truth, single, single_held)
        values["trivial"] = _scores(M.trivial_baseline(shots[0:1]), truth, single, single_held)
        values["refine"]["flash_found"] = float(light is not None)
        rows.append(SetEvalRow(name, group, values, seconds))
        if on_item is not None:
            on_item(i + 1, len(materials))
    return SetEvalReport(rows, given, held, size)


def format_photo_set_table(report: SetEvalReport) -> str:
    """A text table of the means: per method the maps' RMSE, relighting and re-render, then the fit's ratios to
    the trivial maps and to the network alone (each part against its own baselines)."""
    lines = [f"photo sets: {len(report.rows)} materials, {report.given} photos given, {report.held} held back, "
             f"{report.size} px; single photos: {report.held} held back"]
    head = f"{'method':12s}" + "".join(f"{k:>10s}" for k in _METRICS)
    for group in (None, *sorted({r.group for r in report.rows})):
        means = report.means(group)
        if not means:
            continue
        lines += ["", f"[{group or 'all'}]", head]
        for m in METHODS:
            lines.append(f"{m:12s}" + "".join(f"{means[m][k]:10.4f}" for k in _METRICS))
        for fit_method, refs in (("set", ("set_trivial", "set_network")), ("refine", ("trivial", "network"))):
            for ref in refs:
                label = f"{fit_method}/{ref.split('_')[-1][:4]}"
                lines.append(f"{label:12s}" + "".join(f"{means[fit_method][k] / max(means[ref][k], 1e-12):10.3f}"
                                                      for k in _METRICS))
    return "\n".join(lines)
