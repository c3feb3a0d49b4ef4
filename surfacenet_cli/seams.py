"""Tile-grid blockiness of a blended map: its level step across tile seams against elsewhere.

Capture blends overlapping tiles with a cross-fade (:mod:`surfacenet_cli.tiling`), so a tile
whose output sits at its own level (one roughness per tile) does not show a one-pixel jump at
its seam but a ramp ``ramp = overlap - 2 * (overlap // 4)`` pixels wide, centred on the middle
of the overlap. A statistic of neighbouring pixels' differences hardly sees such a ramp; this
one measures the full step, beyond the ramp, and averages it along the seam, where a tile's
level is coherent and texture is not.

The statistic, along one axis (columns; rows likewise, the two pooled). With the mean over one
segment of rows of four strips ``w`` pixels wide outside a ``2 h = ramp`` wide window centred
on column ``c``: ``L = [c - h - w, c - h)``, ``R = [c + h, c + h + w)``, ``LL`` and ``RR``
the next ``w`` columns further out::

    step(c, rows) = (R - L) - (2 h + w) / (2 w) * ((RR - R) + (L - LL))

the level difference across the window, less what the map's local gradient (taken from the
outer strips) predicts for it: a linear trend steps 0, a constant added beyond ``c`` steps by
that constant (per channel). Without the trend term a smooth map's gradients would dominate
the steps and make the ratio depend on where the seams happen to fall on them. ``c`` runs
over the **seam** centres (the middle of each overlap, where one tile hands over to the next)
with ``rows`` each tile row's solo part (between the perpendicular seams' ramps), and over
**control** centres halfway between seams (the middle of a tile, where no seam is) with the
same rows. Then::

    ratio = mean_seams |step| / mean_controls |step|     (summed over channels)

A map without a grid has ``ratio ≈ 1`` (smooth content, texture and noise step alike at
seams and in tile middles); a constant added per tile adds its level differences to every
seam step only (``ratio >> 1``). Averaging along a segment of ``L`` pixels shrinks texture's
share of a step by ``≈ sqrt(L)`` but keeps a tile's level difference whole, which is what
makes a level difference of a few hundredths visible on a textured map.

``w`` defaults to the ramp width, capped so that a control stencil stays inside one tile's
solo region (``h + 2 w <= (stride - ramp) / 2``).

Numpy-only (part of the capture path's library; scripts/tile_grid.py measures with it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .tiling import AxisPlan, TileGrid

__all__ = ["SeamSteps", "seam_centres", "seam_steps"]


@dataclass(frozen=True)
class SeamSteps:
    """The result of :func:`seam_steps`.

    Attributes:
        seam: mean absolute step across seams, summed over channels.
        control: the same at control centres (tile middles).
        ratio: ``seam / control`` (``nan`` when the grid has no seam or control).
        seams, controls: how many segments each mean is over.
    """

    seam: float
    control: float
    ratio: float
    seams: int
    controls: int


def _ramp(axis: AxisPlan) -> int:
    return axis.overlap - 2 * axis.band


def seam_centres(axis: AxisPlan) -> list[float]:
    """Image coordinates (pixel edges, so ``c`` lies between pixels ``c - 1`` and ``c``) of the
    middle of every overlap along ``axis``: tile ``k - 1`` hands over to tile ``k`` there."""
    return [axis.starts[k] + axis.overlap / 2 - axis.before for k in range(1, len(axis.starts))]


def _segments(axis: AxisPlan) -> list[tuple[int, int]]:
    """Each tile's solo part along ``axis`` (image coordinates, clipped): between its seams' ramps."""
    half = _ramp(axis) / 2
    edges = [0.0, *seam_centres(axis), float(axis.length)]
    out = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        a = int(np.ceil(lo + (half if lo > 0 else 0)))
        b = int(np.floor(hi - (half if hi < axis.length else 0)))
        if b > a:
            out.append((a, b))
    return out


def _centres(axis: AxisPlan, width: int | None) -> tuple[list[int], list[int], int, int]:
    """Seam and control centres (integer pixel edges), the half window ``h`` and strip width ``w``."""
    ramp = _ramp(axis)
    stride = axis.tile - axis.overlap
    h = (ramp + 1) // 2
    w = width if width is not None else max(1, min(ramp, ((stride - ramp) // 2 - h) // 2))
    seams = [int(round(c)) for c in seam_centres(axis)]
    controls: set[int] = set()
    for c in seams:
        controls.update((c - stride // 2, c + stride // 2))
    def inside(c: int) -> bool:
        return c - h - 2 * w >= 0 and c + h + 2 * w <= axis.length

    return [c for c in seams if inside(c)], [c for c in sorted(controls) if inside(c)], h, w


def _steps(values: np.ndarray, axis: AxisPlan, across: AxisPlan, width: int | None) -> tuple[list, list]:
    """Signed segment steps ``(n, C)`` along axis 1 of ``values`` (``(H, W, C)``): seams, controls."""
    seams, controls, h, w = _centres(axis, width)
    segments = _segments(across)
    # Column means of each row segment: (n_segments, W, C), then strips by differencing a cumsum.
    means = np.stack([values[a:b].mean(axis=0, dtype=np.float64) for a, b in segments])
    csum = np.concatenate([np.zeros_like(means[:, :1]), np.cumsum(means, axis=1)], axis=1)

    def strip(a: int) -> np.ndarray:
        return (csum[:, a + w] - csum[:, a]) / w

    def step(c: int) -> np.ndarray:
        ll, left, right, rr = strip(c - h - 2 * w), strip(c - h - w), strip(c + h), strip(c + h + w)
        return (right - left) - (2 * h + w) / (2 * w) * ((rr - right) + (left - ll))

    return [step(c) for c in seams], [step(c) for c in controls]


def seam_steps(values: np.ndarray, grid: TileGrid, *, width: int | None = None) -> SeamSteps:
    """Tile-seam blockiness of a map blended on ``grid`` (see the module docstring).

    Args:
        values: ``(H, W)`` or ``(H, W, C)`` map, any float dtype, ``(H, W) == (grid.height, grid.width)``.
        grid: the tile grid it was blended on (:func:`surfacenet_cli.tiling.plan_tiles`).
        width: strip width ``w`` in pixels (default: the ramp width, capped as the docstring says).

    Returns:
        :class:`SeamSteps`; ``ratio`` about 1 without a tile grid, well above 1 with one.

    Raises:
        ValueError: a map whose size is not the grid's.
    """
    values = np.asarray(values)
    if values.ndim == 2:
        values = values[..., None]
    if values.shape[:2] != (grid.height, grid.width):
        raise ValueError(f"map is {values.shape[:2]}, the grid was planned for {(grid.height, grid.width)}")
    seams, controls = _steps(values, grid.cols, grid.rows, width)
    s2, c2 = _steps(values.transpose(1, 0, 2), grid.rows, grid.cols, width)
    seams, controls = seams + s2, controls + c2
    if not seams or not controls:
        return SeamSteps(float("nan"), float("nan"), float("nan"), 0, 0)
    s = np.concatenate(seams)
    c = np.concatenate(controls)
    seam = float(np.abs(s).mean(axis=0).sum())
    control = float(np.abs(c).mean(axis=0).sum())
    ratio = seam / control if control > 0 else (float("inf") if seam > 0 else float("nan"))
    return SeamSteps(seam, control, ratio, len(s), len(c))
