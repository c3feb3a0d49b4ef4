"""``make eval``'s photo-set part: validation materials shot as photo sets, fitted, and relit under held-back flashes.

Per material (its true maps ``(1, 10, S, S)``), seeded by its name:

* ``given + held`` phone poses over the window (:func:`.synthetic.draw_poses`; the first the most
  frontal) and rectified flash photos from each (:func:`.synthetic.shoot_rectified`: exposure
  locked, sensor noise, 8-bit sRGB);
* four methods' maps:

  ============  ==================================================================================
  ``set``       ``capture-set``'s fit of the ``given`` photos (true cameras and flashes, as
                ``cameras.json`` gives them), from the network's maps of the frontal photo
  ``refine``    ``capture --refine`` of the frontal photo alone: its flash from capture's estimate
  ``network``   the network alone on the frontal photo (capture's path)
  ``trivial``   the frontal photo as diffuse, a flat normal, roughness 0.5, F0 0.04
  ============  ==================================================================================

* the metrics: each map's RMSE against the truth (:func:`surfacenet_cli.training.metrics.map_rmse`:
  normals as ``(n + 1) / 2``), and the **relighting** RMSE: the maps rendered under the ``held``
  held-back flashes, against those photos (sRGB, clipped to [0, 1], every pixel). Every method's
  gain (exposure times flash power) is fitted to the frontal photo under its true flash, so a method
  is judged on its maps, not on its light estimate. ``rerender``: the same on the photos a method
  saw (the frontal one for single-photo methods).
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from ..conventions import MAP_NAMES
from ..rendering.photo import linear_to_srgb
from . import fit as FT
from . import synthetic as S
from .settings import settings_for

__all__ = ["METHODS", "SetEvalRow", "SetEvalReport", "evaluate_photo_sets", "format_photo_set_table"]

METHODS = ("set", "refine", "network", "trivial")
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
        triv = M.trivial_baseline(photos[0:1])
        seconds: dict[str, float] = {}
        result = FT.fit_maps(obs, net, settings_for(given))
        seconds["set"] = result.seconds
        light = _estimated_light(frontal.photos[0].permute(1, 2, 0).numpy())
        if light is None:
            refined = net  # no flash found: --refine refuses the photo; the network's maps stand
        else:
            r = FT.fit_maps(replace(frontal, cameras=light.clone(), lights=light.clone()), net, settings_for(1))
            refined, seconds["refine"] = r.maps, r.seconds
        values: dict[str, dict[str, float]] = {}
        for method, maps in (("set", result.maps), ("refine", refined), ("network", net), ("trivial", triv)):
            gain = float(FT.fit_gains(maps, frontal)[0])
            errors = {k: float(v) for k, v in M.map_rmse(maps, truth).items()}
            seen = obs if method == "set" else frontal
            values[method] = {**errors, "relit": _relit(maps, held_obs, gain), "rerender": _relit(maps, seen, gain)}
        rows.append(SetEvalRow(name, group, values, seconds))
        if on_item is not None:
            on_item(i + 1, len(materials))
    return SetEvalReport(rows, given, held, size)


def format_photo_set_table(report: SetEvalReport, groups: Mapping[str, str] | None = None) -> str:
    """A text table of the means: per method the maps' RMSE, relighting and re-render, and ratios to the trivial
    maps and to the network alone."""
    lines = [f"photo sets: {len(report.rows)} materials, {report.given} photos given, {report.held} held back, "
             f"{report.size} px"]
    head = f"{'method':10s}" + "".join(f"{k:>10s}" for k in _METRICS)
    for group in (None, *sorted({r.group for r in report.rows})):
        means = report.means(group)
        if not means:
            continue
        lines += ["", f"[{group or 'all'}]", head]
        for m in METHODS:
            lines.append(f"{m:10s}" + "".join(f"{means[m][k]:10.4f}" for k in _METRICS))
        for ref in ("trivial", "network"):
            for m in ("set", "refine"):
                lines.append(f"{m + '/' + ref[:4]:10s}"
                             + "".join(f"{means[m][k] / max(means[ref][k], 1e-12):10.3f}" for k in _METRICS))
    return "\n".join(lines)
