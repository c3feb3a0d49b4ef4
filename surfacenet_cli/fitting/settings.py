"""How much the fit may change, and how long it runs, as a function of the number of photos.

One photo under a co-located flash constrains a pixel's colour under one light direction: it
cannot tell a bump from a shade of albedo, nor a rough specular from a smooth one away from the
highlight. Several photos from other positions constrain the normal (the shading moves), and the
specular lobe where the highlights pass. So the weights loosen with the number of photos
(:func:`settings_for`); the values and how they were chosen are in ``docs/capture-set.md``.

Resolution caps: the long side, in pixels, of the grid a map's correction lives on
(:class:`surfacenet_cli.fitting.parameters.OffsetField`); ``FULL`` is the maps' own resolution,
0 leaves the map at the start.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType

__all__ = ["FULL", "FitSettings", "settings_for"]

#: A resolution cap that never binds.
FULL = 1 << 30


def _frozen(values: Mapping[str, float]) -> Mapping[str, float]:
    return MappingProxyType(dict(values))


@dataclass(frozen=True)
class FitSettings:
    """The fit's knobs.

    Attributes:
        caps: map name -> resolution cap of its correction (see the module docstring).
        start_weight: map name -> weight of the squared distance to the start (metric encoding).
        smooth_weight: map name -> weight of the total variation of its correction.
        exposure_weight: weight of the squared log-exposures (0: exposures free).
        coarsest: long side of the first level of the pyramid (levels double up to the maps' size).
        iterations: Adam steps at the coarsest level; each finer level runs ``decay`` times fewer
            (at least ``min_iterations``).
        decay: ratio of the iterations of a level to those of the next coarser one.
        min_iterations: fewest steps at any level.
        lr: Adam learning rate, per map and ``"gain"`` (the light power and the exposures).
        outlier_ratio: a photo whose residual after the first level is more than this many times
            the median of the others (and ``outlier_floor`` above it) is left out; 0: never.
        outlier_floor: the least excess RMSE (sRGB units) that makes a photo an outlier.
        chunk_pixels: most pixels rendered at once (memory: ~0.2 KB per pixel with gradients).
        max_fit_side: levels whose long side is above this are not iterated: the field is upsampled and
            the diffuse solved in closed form at the maps' size (:mod:`.closed_form`).
        global_search: search the roughness and specular levels first (:mod:`.initial`).
        normal_as_height: fit the normals' correction as a height field (integrable relief), else as
            free slopes per pixel (:class:`.parameters.OffsetField`).
        normal_first_level: the first level (0 = coarsest) at which the normals move.
        seed: the fit draws nothing at random today; recorded for reproducibility.
    """

    caps: Mapping[str, int] = field(default_factory=lambda: _frozen({}))
    start_weight: Mapping[str, float] = field(default_factory=lambda: _frozen({}))
    smooth_weight: Mapping[str, float] = field(default_factory=lambda: _frozen({}))
    exposure_weight: float = 0.01
    coarsest: int = 64
    iterations: int = 150
    decay: float = 0.6
    min_iterations: int = 20
    lr: Mapping[str, float] = field(default_factory=lambda: _frozen(
        {"diffuse": 0.05, "normal": 0.03, "roughness": 0.05, "specular": 0.05, "gain": 0.05}))
    outlier_ratio: float = 2.5
    outlier_floor: float = 0.03
    chunk_pixels: int = 1 << 20
    max_fit_side: int = FULL
    global_search: bool = True
    normal_as_height: bool = True
    normal_first_level: int = 1
    seed: int = 0

    def with_(self, **changes) -> FitSettings:
        """A copy with some fields replaced (mappings are frozen)."""
        for key in ("caps", "start_weight", "smooth_weight", "lr"):
            if key in changes:
                changes[key] = _frozen(changes[key])
        return replace(self, **changes)


def settings_for(photos: int) -> FitSettings:
    """The settings for a set of ``photos`` photos (1: ``capture --refine``; 2+: ``capture-set``)."""
    if photos < 1:
        raise ValueError(f"a fit needs at least one photo, got {photos}")
    if photos == 1:
        return FitSettings().with_(
            caps={"diffuse": FULL, "normal": 0, "roughness": 8, "specular": 8},
            start_weight={"diffuse": 0.0, "normal": 0.0, "roughness": 1.0, "specular": 10.0},
            smooth_weight={"diffuse": 0.0, "roughness": 0.05, "specular": 0.05},
            exposure_weight=0.0,
            outlier_ratio=0.0,
            max_fit_side=512,
        )
    return FitSettings().with_(
        caps={"diffuse": FULL, "normal": FULL, "roughness": FULL, "specular": 16},
        start_weight={"diffuse": 0.0, "normal": 0.0, "roughness": 0.3, "specular": 3.0},
        smooth_weight={"diffuse": 0.0, "normal": 0.0, "roughness": 0.0, "specular": 0.0},
    )
