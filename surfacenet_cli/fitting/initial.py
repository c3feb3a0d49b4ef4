"""The fit's global start: the roughness and specular *levels* chosen by search before gradient descent.

Gradient descent from a network's maps finds the nearest explanation of the photos, and for a glossy
or metallic material that is often a wrong one: a network that calls a metal a dielectric, or a
glossy floor rough, leaves a highlight the descent explains by tilting the normals (measured: the
normals of the des19 steels and an ambientCG metal came out 3-50x worse than a flat map). So, at
the coarsest level, every combination of a few roughness levels and specular levels is tried, each
with its best diffuse albedo in closed form (:mod:`.closed_form`), alternating with the photos' gains
``g_k`` (least squares; fixed by the paper samples when there are any). The combination with the
lowest photo loss (:func:`.priors.photo_loss`) wins; the start keeps its spatial pattern: its
roughness is shifted in logit space to the chosen level, its specular replaced by the chosen F0
(grey, or tinted by the photos' mean colour, as a metal's), its diffuse scaled per channel to
the closed-form solution's mean. The start as it is is always a candidate, so a start that explains
the photos best is kept unchanged.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch

from ..conventions import CHANNEL_SLICES
from ..rendering.point_light import render_point_light
from . import priors
from .closed_form import lambert_and_specular
from .observations import Observations

__all__ = ["ROUGHNESS_LEVELS", "SPECULAR_LEVELS", "TINTED_LEVELS", "METAL_MAX_DIFFUSE", "METAL_F0", "GlobalStart",
           "global_start"]

#: Roughness levels tried (perceptual r; ``None``: the start's own).
ROUGHNESS_LEVELS: tuple[float | None, ...] = (None, 0.08, 0.15, 0.25, 0.4, 0.6, 0.8)
#: F0 levels tried (``None``: the start's own): a dielectric's 0.04, a grey metal's 0.9.
SPECULAR_LEVELS: tuple[float | None, ...] = (None, 0.04, 0.9)
#: Metal-like F0 levels, tinted by the photos' mean colour.
TINTED_LEVELS: tuple[float, ...] = (0.5, 0.9)
#: A metal has (almost) no diffuse albedo: a candidate F0 above :data:`METAL_F0` is kept only where the
#: diffuse solved with it stays below this mean; else a bright specular is explaining a dielectric.
METAL_MAX_DIFFUSE = 0.08
METAL_F0 = 0.2
#: Relative photo-loss margin within which F0 = 0.04 is preferred to the start's specular.
DIELECTRIC_TIE = 0.02


@dataclass(frozen=True)
class GlobalStart:
    """The chosen levels.

    Attributes:
        maps: ``(1, 10, H, W)`` the start with the chosen levels (at the start's resolution).
        gains: ``(K,)`` the photos' gains found with them.
        roughness: the chosen roughness level (``None``: the start's).
        specular: the chosen F0: ``None`` (the start's), a grey level, or ``("tinted", level)``.
        loss: its photo loss; ``start_loss``: the start's own (both at the search's level).
        kept: whether the fit went on from these levels (they race the start's through the coarse
            levels, :func:`surfacenet_cli.fitting.fit.fit_maps`).
        alternative: when a metal won, the best dielectric's levels, which race too.
    """

    maps: torch.Tensor
    gains: torch.Tensor
    roughness: float | None
    specular: float | tuple[str, float] | None
    loss: float
    start_loss: float
    kept: bool = True
    alternative: GlobalStart | None = None

    @property
    def is_metal(self) -> bool:
        """A metal's F0 was chosen (tinted, or grey above :data:`METAL_F0`)."""
        return self.specular is not None and (isinstance(self.specular, tuple) or self.specular > METAL_F0)


def _logit(x: torch.Tensor) -> torch.Tensor:
    x = x.clamp(1e-3, 1 - 1e-3)
    return torch.log(x) - torch.log1p(-x)


def _with_levels(maps: torch.Tensor, roughness: float | None, specular, tint: torch.Tensor) -> torch.Tensor:
    out = maps.clone()
    if roughness is not None:
        r = out[:, CHANNEL_SLICES["roughness"]]
        shifted = _logit(r) - _logit(r).mean() + _logit(torch.tensor(roughness))
        out[:, CHANNEL_SLICES["roughness"]] = torch.sigmoid(shifted)
    if specular is not None:
        if isinstance(specular, tuple):
            f0 = (specular[1] * tint).clamp(0.0, 1.0)
        else:
            f0 = torch.full((3,), float(specular))
        out[:, CHANNEL_SLICES["specular"]] = f0.view(1, 3, 1, 1).expand_as(out[:, CHANNEL_SLICES["specular"]])
    return out


def _solve(maps: torch.Tensor, obs: Observations, gains: torch.Tensor, fixed_gains: bool,
           rounds: int = 3) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Closed-form diffuse (and gains) for fixed normals, roughness, specular: ``(diffuse (1, 3, H, W), gains, loss)``."""
    lambert, spec = lambert_and_specular(maps, obs.cameras, obs.lights)
    y, valid = obs.photos, obs.valid
    g = gains.clone()
    diffuse = maps[:, CHANNEL_SLICES["diffuse"]]
    for _ in range(rounds):
        gv = g.view(-1, 1, 1, 1)
        num = (gv * lambert * (y - gv * spec) * valid).sum(0, keepdim=True)
        den = (gv * gv * lambert * lambert * valid).sum(0, keepdim=True)
        diffuse = torch.where(den > 0, num / den.clamp_min(1e-20), diffuse).clamp(0.0, 1.0)
        if fixed_gains:
            break
        pred = diffuse * lambert + spec
        g = ((pred * y * valid).sum((1, 2, 3)) / (pred * pred * valid).sum((1, 2, 3)).clamp_min(1e-20)).clamp_min(1e-8)
    pred = g.view(-1, 1, 1, 1) * (diffuse * lambert + spec)
    total, count = priors.photo_loss(pred, priors._srgb(y), valid)
    return diffuse, g, float(total / count.clamp_min(1.0))


def _levelled(start: torch.Tensor, start_diffuse: torch.Tensor, rough, spec, tint: torch.Tensor,
              diffuse: torch.Tensor) -> torch.Tensor:
    """The full-resolution start with the chosen levels; its diffuse scaled per channel to the closed-form
    solution's mean (``start_diffuse`` and ``diffuse``: the coarse start's and the solution)."""
    out = _with_levels(start, rough, spec, tint)
    ratio = (diffuse.mean((0, 2, 3)) / start_diffuse.mean((0, 2, 3)).clamp_min(1e-4)).clamp(0.2, 5.0)
    out[:, CHANNEL_SLICES["diffuse"]] = (out[:, CHANNEL_SLICES["diffuse"]] * ratio.view(1, 3, 1, 1)).clamp(0.0, 1.0)
    return out


def global_start(start: torch.Tensor, start_coarse: torch.Tensor, obs: Observations, gains: torch.Tensor, *,
                 fixed_gains: bool) -> GlobalStart:
    """Search the roughness and specular levels (see the module docstring).

    Args:
        start: ``(1, 10, H, W)`` the start at full resolution (the levels are applied to it).
        start_coarse: the start at ``obs``'s (coarse) size.
        obs: the observations at the search's size.
        gains: ``(K,)`` the photos' starting gains.
        fixed_gains: the gains are known (paper samples) and not re-fitted.
    """
    with torch.no_grad():
        d = start_coarse[:, CHANNEL_SLICES["diffuse"]]
        # A metal's colour is its F0's, which is the photos' colour: tint by their mean (valid pixels).
        mean = (obs.photos * obs.valid).sum((0, 2, 3)) / obs.valid.sum().clamp_min(1.0)
        tint = mean / mean.max().clamp_min(1e-6)
        base_loss = None
        best = None
        dielectrics: dict = {}
        best_dielectric = None
        candidates = itertools.product(ROUGHNESS_LEVELS, (*SPECULAR_LEVELS, *(("tinted", t) for t in TINTED_LEVELS)))
        for rough, spec in candidates:
            maps = _with_levels(start_coarse, rough, spec, tint)
            if rough is None and spec is None:
                # The start as it is (its own diffuse): always a candidate, and the reference.
                _, g, _ = _solve(maps, obs, gains, fixed_gains, rounds=1)
                pred = render_point_light(maps, obs.cameras, obs.lights) * g.view(-1, 1, 1, 1)
                total, count = priors.photo_loss(pred, priors._srgb(obs.photos), obs.valid)
                base_loss = float(total / count.clamp_min(1.0))
            diffuse, g, loss = _solve(maps, obs, gains, fixed_gains)
            metal = spec is not None and (isinstance(spec, tuple) or spec > METAL_F0)
            if metal and float(diffuse.mean()) > METAL_MAX_DIFFUSE:
                continue
            if best is None or loss < best[0]:
                best = (loss, rough, spec, diffuse, g)
            if not metal and (best_dielectric is None or loss < best_dielectric[0]):
                best_dielectric = (loss, rough, spec, diffuse, g)
            if spec == 0.04:
                dielectrics[rough] = (loss, diffuse, g)
        loss, rough, spec, diffuse, g = best
        dielectric = dielectrics.get(rough)
        # Occam: a dielectric's F0 of 0.04 (nearly every non-metal's) wins a near tie with the start's own
        # specular, whose spatial noise the photos cannot confirm.
        if spec is None and dielectric is not None and dielectric[0] <= loss * (1 + DIELECTRIC_TIE):
            loss, spec, diffuse, g = dielectric[0], 0.04, dielectric[1], dielectric[2]
        if base_loss is not None and base_loss <= loss:
            return GlobalStart(start, gains, None, None, base_loss, base_loss)
        alternative = None
        is_metal = spec is not None and (isinstance(spec, tuple) or spec > METAL_F0)
        if is_metal and best_dielectric is not None:
            # A dark glossy dielectric can pass for a metal at this level: the best dielectric races it.
            d_loss, d_rough, d_spec, d_diffuse, d_g = best_dielectric
            alternative = GlobalStart(_levelled(start, d, d_rough, d_spec, tint, d_diffuse), d_g, d_rough, d_spec,
                                      d_loss, base_loss if base_loss is not None else d_loss)
        return GlobalStart(_levelled(start, d, rough, spec, tint, diffuse), g, rough, spec, loss,
                           base_loss if base_loss is not None else loss, alternative=alternative)
