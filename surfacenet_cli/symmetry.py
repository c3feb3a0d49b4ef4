"""Flip averaging: run the generator on flipped and transposed copies of a tile and average.

A flat material photographed from above stays a valid photo of a (mirrored or turned) material
when the image is flipped or transposed, and training shows the network every such copy, so its
predictions should agree up to the same transform. They do not exactly; averaging the ``count``
predictions, each mapped back, removes part of the error that does not follow the image
(an ensemble at ``count`` times the compute).

The transforms are the 8 symmetries of the pixel grid: transpose (``T``), then horizontal flip
(``H``, columns reversed), then vertical flip (``V``, rows reversed). Normal vectors turn with the
image, in the conventions' frame (x right, y up, OpenGL):

- ``H`` negates ``n_x``; ``V`` negates ``n_y``;
- ``T`` swaps rows and columns, which maps ``(n_x, n_y)`` to ``(-n_y, -n_x)`` (x right = columns,
  y up = minus rows).

Numpy-only: part of the capture path.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["FLIP_COUNTS", "GridSymmetry", "symmetries", "apply", "undo", "flip_averaged"]

#: Allowed numbers of averaged copies (1: no averaging).
FLIP_COUNTS: tuple[int, ...] = (1, 2, 4, 8)


@dataclass(frozen=True)
class GridSymmetry:
    """``transpose`` first, then ``hflip`` (reverse columns), then ``vflip`` (reverse rows)."""

    transpose: bool = False
    hflip: bool = False
    vflip: bool = False


_ORDER: tuple[GridSymmetry, ...] = (
    GridSymmetry(),
    GridSymmetry(hflip=True),
    GridSymmetry(vflip=True),
    GridSymmetry(hflip=True, vflip=True),
    GridSymmetry(transpose=True),
    GridSymmetry(transpose=True, hflip=True),
    GridSymmetry(transpose=True, vflip=True),
    GridSymmetry(transpose=True, hflip=True, vflip=True),
)


def symmetries(count: int) -> tuple[GridSymmetry, ...]:
    """The first ``count`` symmetries: 1 identity; 2 adds the horizontal flip; 4 all flips; 8 with
    transposes.

    Raises:
        ValueError: ``count`` not in :data:`FLIP_COUNTS`.
    """
    if count not in FLIP_COUNTS:
        raise ValueError(f"flip count must be one of {', '.join(map(str, FLIP_COUNTS))}; got {count}")
    return _ORDER[:count]


def apply(batch: np.ndarray, sym: GridSymmetry, vector: slice | None = None) -> np.ndarray:
    """``sym`` applied to the pixel grid of ``(B, C, H, W)``; a contiguous copy (``(B, C, W, H)``
    when transposed). ``vector``: channels of an input ``(x, y)`` vector in the normals' frame
    (the light-offset channels of :mod:`surfacenet_cli.light`), turned with the image as normals are."""
    out = batch
    if sym.transpose:
        out = out.swapaxes(-1, -2)
    if sym.hflip:
        out = out[..., ::-1]
    if sym.vflip:
        out = out[..., ::-1, :]
    out = np.ascontiguousarray(out) if vector is None else np.array(out, dtype=batch.dtype, order="C")
    if vector is not None:
        vx, vy = vector.start, vector.start + 1
        if sym.transpose:
            x = out[:, vx].copy()
            out[:, vx] = -out[:, vy]
            out[:, vy] = -x
        if sym.hflip:
            out[:, vx] *= -1
        if sym.vflip:
            out[:, vy] *= -1
    return out


def undo(maps: np.ndarray, sym: GridSymmetry, normal: slice | None) -> np.ndarray:
    """Map predictions made on ``apply(x, sym)`` back to ``x``'s grid and frame.

    Args:
        maps: ``(B, C, H', W')`` predicted maps in the conventions' ranges (normals as vectors).
        sym: the symmetry the input was given.
        normal: channels of the normal's ``(x, y, z)`` in ``maps``, or ``None`` without normals.

    Returns:
        ``(B, C, H, W)`` contiguous, a new array.
    """
    out = maps
    if sym.vflip:
        out = out[..., ::-1, :]
    if sym.hflip:
        out = out[..., ::-1]
    if sym.transpose:
        out = out.swapaxes(-1, -2)
    out = np.array(out, dtype=maps.dtype, order="C")
    if normal is not None:
        nx, ny = normal.start, normal.start + 1
        # The vectors are undone in the same order as the pixels: V, H, then T (each its own inverse).
        if sym.hflip:
            out[:, nx] *= -1
        if sym.vflip:
            out[:, ny] *= -1
        if sym.transpose:
            x = out[:, nx].copy()
            out[:, nx] = -out[:, ny]
            out[:, ny] = -x
    return out


def flip_averaged(infer: Callable[[np.ndarray], np.ndarray], count: int,
                  normal: slice | None, vector: slice | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """``infer`` averaged over ``count`` symmetries of its input (``infer`` itself when 1).

    Args:
        infer: ``(B, C_in, H, W)`` -> ``(B, C, H, W)`` maps in the conventions' ranges.
        count: one of :data:`FLIP_COUNTS`.
        normal: channels of the normal vector in the output, or ``None``.
        vector: channels of a vector in the input (see :func:`apply`), or ``None``.
    """
    syms = symmetries(count)
    if count == 1:
        return infer

    def averaged(batch: np.ndarray) -> np.ndarray:
        total = undo(infer(apply(batch, syms[0], vector)), syms[0], normal)
        for sym in syms[1:]:
            total += undo(infer(apply(batch, sym, vector)), sym, normal)
        total *= np.float32(1.0 / count)
        return total

    return averaged
