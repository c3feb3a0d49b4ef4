"""The crop-size curriculum: which crop side each training step uses.

A schedule is a list of phases over the run's fraction ``t = step / steps``::

    [{"until": 0.7, "sizes": [96, 128], "weights": [1, 2]},
     {"until": 0.95, "sizes": [128, 192]},
     {"until": 1.0, "sizes": [192, 256]}]

Phase ``i`` covers ``until[i-1] <= t < until[i]``; each step of it draws one side from ``sizes``
with probability proportional to ``weights`` (uniform when left out). Every sample of a step has
that side (one batch is one tensor). The draw comes from the step's own random stream
(:func:`.seeding.step_generator` with the ``crop`` stream, rank 0 on every rank so that
data-parallel ranks agree), so a resumed run sees the same sides. An empty schedule means every
step uses ``crop_size``.

Why: most samples are cheap small crops (the step's cost is about proportional to the crop's
pixels), and the larger sides late in the run, together with the varying sides throughout, teach
the generator that its context may be any size — capture runs it on tiles larger than any crop.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from ..errors import InputError

__all__ = ["CropPhase", "parse_crop_schedule", "crop_at", "largest_crop", "expected_pixels"]

#: Smallest crop side a phase may use: the patch discriminator's 6 convolutions need 64 px.
MIN_CROP = 64


@dataclass(frozen=True)
class CropPhase:
    """One phase: steps with ``t < until`` (and past the previous phase) draw a side from ``sizes``.

    Attributes:
        until: end of the phase as a fraction of the run's steps, in (0, 1].
        sizes: crop sides in pixels, multiples of 8.
        weights: relative probabilities of ``sizes`` (positive).
    """

    until: float
    sizes: tuple[int, ...]
    weights: tuple[float, ...]


def parse_crop_schedule(spec: Sequence[Mapping[str, Any]] | None, crop_size: int) -> tuple[CropPhase, ...]:
    """Check a ``crop_schedule`` config value and return its phases (empty: no curriculum).

    Raises :class:`InputError` for a malformed phase, a side that is not a multiple of 8, under
    :data:`MIN_CROP` or over ``crop_size`` (the largest side; it sizes the data banks and the
    real-photo crops), non-increasing ``until`` values or a last phase that ends before 1.
    """
    if not spec:
        return ()
    if not isinstance(spec, Sequence) or isinstance(spec, (str, bytes)):
        raise InputError(f"config crop_schedule must be a list of {{until, sizes, weights}}; got {spec!r}")
    phases = []
    previous = 0.0
    for i, phase in enumerate(spec):
        where = f"config crop_schedule[{i}]"
        if not isinstance(phase, Mapping) or set(phase) - {"until", "sizes", "weights"} or "sizes" not in phase:
            raise InputError(f"{where} must be {{until, sizes[, weights]}}; got {phase!r}")
        until = phase.get("until", 1.0)
        if not isinstance(until, (int, float)) or not previous < until <= 1.0:
            raise InputError(f"{where}.until must be in ({previous:g}, 1] (increasing); got {until!r}")
        sizes = phase["sizes"]
        if (not isinstance(sizes, Sequence) or not sizes
                or not all(isinstance(s, int) and not isinstance(s, bool) for s in sizes)):
            raise InputError(f"{where}.sizes must be a non-empty list of integers; got {sizes!r}")
        bad = [s for s in sizes if s % 8 or not MIN_CROP <= s <= crop_size]
        if bad:
            raise InputError(f"{where}.sizes must be multiples of 8 in [{MIN_CROP}, crop_size={crop_size}]; "
                             f"got {bad}")
        weights = phase.get("weights", [1.0] * len(sizes))
        if (not isinstance(weights, Sequence) or len(weights) != len(sizes)
                or not all(isinstance(w, (int, float)) and w > 0 for w in weights)):
            raise InputError(f"{where}.weights must be {len(sizes)} positive numbers; got {weights!r}")
        phases.append(CropPhase(float(until), tuple(int(s) for s in sizes), tuple(float(w) for w in weights)))
        previous = float(until)
    if previous < 1.0:
        raise InputError(f"config crop_schedule must cover the whole run: the last until is {previous:g}, not 1")
    return tuple(phases)


def _phase(phases: Sequence[CropPhase], step: int, total_steps: int) -> CropPhase:
    t = step / max(1, total_steps)
    for phase in phases:
        if t < phase.until:
            return phase
    return phases[-1]


def crop_at(phases: Sequence[CropPhase], step: int, total_steps: int, *, seed: int, default: int) -> int:
    """The crop side of step ``step`` (0-based) of a ``total_steps`` run; ``default`` without phases."""
    if not phases:
        return int(default)
    phase = _phase(phases, step, total_steps)
    if len(phase.sizes) == 1:
        return phase.sizes[0]
    import torch

    from .seeding import step_generator

    g = step_generator(seed, step, 0, "crop")
    index = int(torch.multinomial(torch.tensor(phase.weights, dtype=torch.float64), 1, generator=g))
    return phase.sizes[index]


def largest_crop(phases: Sequence[CropPhase], steps_done: int, total_steps: int, *, default: int) -> int:
    """The largest crop side a run's first ``steps_done`` steps can have drawn: the largest side of
    the phases entered so far (:func:`crop_at`'s phases); ``default`` without phases."""
    if not phases:
        return int(default)
    current = phases.index(_phase(phases, max(0, steps_done - 1), total_steps))
    return max(max(p.sizes) for p in phases[: current + 1])


def expected_pixels(phases: Sequence[CropPhase], default: int) -> float:
    """Mean crop pixels per sample over a whole run (phases weighted by their length)."""
    if not phases:
        return float(default * default)
    total, start = 0.0, 0.0
    for phase in phases:
        mean = sum(w * s * s for s, w in zip(phase.sizes, phase.weights, strict=True)) / sum(phase.weights)
        total += (phase.until - start) * mean
        start = phase.until
    return total
