"""Overlapping-tile inference: plan a tile grid, stream tiles through a model, blend the outputs.

The photo is (virtually) padded, cut into a regular grid of equal tiles that overlap by
``overlap`` pixels, each tile is run through the model, and the tile outputs are blended with a
separable window that is a partition of unity: at every pixel the weights of the tiles covering
it sum to 1, so a spatially constant output stays constant and a purely local network gives the
same result tiled or not.

Along one axis, two neighbouring tiles share ``overlap`` pixels, laid out as::

    tile i   ... 1 1 1 | 1 .. 1 (band) | cos² ramp 1 -> 0 | 0 .. 0 (band) |
    tile i+1           | 0 .. 0 (band) | sin² ramp 0 -> 1 | 1 .. 1 (band) | 1 1 1 ...

The ``band`` (``overlap // 4`` pixels) next to each tile's inner edge gets weight 0: those
pixels were computed by the network with its own zero padding instead of real context, so they
are the least trustworthy. A network whose receptive field reaches at most ``band`` pixels
therefore gives exactly the whole-image result everywhere except within ``band`` pixels of the
image border, where the virtual padding differs from the network's own.

Padding. The image is extended by ``band`` pixels of context on each side (so border pixels
are never in a tile's zero-weight band), plus the few pixels needed to make the grid fit
exactly with tiles whose sides are multiples of the model's ``multiple_of``. It is *reflect*
padding by default (mirror without repeating the edge; for 1-pixel sides, where reflection is
undefined, the edge is repeated) and *wrap* padding with ``seamless=True``, which treats the
photo as one period of a tileable texture, so the maps tile too. The padding is small on
purpose: a 256² photo with ``tile=256, overlap=64`` is one 288² tile, not a 3x3 grid. The
padding is never materialised: tiles are gathered from the image through index arrays.

Memory. :func:`tiled_inference` accumulates each batch of tile outputs straight into the
``(H, W, C)`` float32 result (no per-tile outputs of the whole image are kept, and no weight
accumulator is needed because the weights already sum to 1). Peak memory is therefore the
input image, the result (``4 * C * H * W`` bytes: 2.7 GB for 8192² x 10 channels) and one batch
of tiles (``batch * (C_in + C) * tile_h * tile_w * 4`` bytes plus the network's activations).

Levelling (``level=`` of :func:`tiled_inference`). A network that sees one tile at a time may
put each tile at its own level (one roughness per tile); the cross-fade then turns the
differences into a grid of ramps. Two neighbouring tiles both computed the pixels of their
shared ramp, so their disagreement there is measured, not guessed: :func:`overlap_means`
records each tile's mean over each ramp it shares (per channel), :func:`solve_offsets` finds
one additive offset per tile and channel that makes neighbours agree in the least-squares
sense, held towards 0 by a weak prior (:data:`LEVEL_PRIOR`) so that a bias common to all tile
edges cannot accumulate into a ramp across the photo, and the offsets are blended with the
tiles' own weights (:func:`offset_field`; adding ``o_k`` to tile ``k`` before the blend is the
same as adding ``sum_k w_k o_k`` after it, because the blend is linear). What the tiles agree
on is left alone, so real changes of the material pass; only the tiles' disagreement goes.
Streaming is kept: a tile contributes ``4 * C`` numbers to the solve, which runs after the last
tile.

Numpy-only: part of the capture path.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "AxisPlan",
    "TileGrid",
    "Tile",
    "plan_axis",
    "plan_tiles",
    "axis_weights",
    "tile_weights",
    "source_indices",
    "iter_tiles",
    "gather_tile",
    "blend_tile",
    "blend_tiles",
    "LEVEL_PRIOR",
    "overlap_means",
    "solve_offsets",
    "offset_field",
    "tiled_inference",
]

#: Weight of the prior ``sum_k |o_k|²`` against each neighbour pair's ``|disagreement|²`` in
#: :func:`solve_offsets`: a tile's offset is pulled towards 0 as strongly as towards a tenth of
#: one neighbour, so a disagreement is spread over ``≈ 1 / sqrt(LEVEL_PRIOR) ≈ 3`` tiles at most
#: and a bias shared by every tile edge cannot integrate into a level ramp across the photo.
LEVEL_PRIOR = 0.1


@dataclass(frozen=True)
class AxisPlan:
    """The tiling of one image axis.

    Attributes:
        length: image size along the axis (pixels).
        tile: tile size along the axis (a multiple of the model's ``multiple_of``).
        overlap: pixels shared by two neighbouring tiles.
        band: zero-weight pixels at each tile's inner edges (see the module docstring).
        before: virtual padding before the image (pixels).
        after: virtual padding after the image.
        starts: start of each tile in padded coordinates (tile ``k`` covers
            ``[starts[k], starts[k] + tile)``); the stride is ``tile - overlap``.
    """

    length: int
    tile: int
    overlap: int
    band: int
    before: int
    after: int
    starts: tuple[int, ...]

    @property
    def padded(self) -> int:
        return self.before + self.length + self.after


@dataclass(frozen=True)
class TileGrid:
    """A tile grid over an ``(height, width)`` image; build it with :func:`plan_tiles`."""

    rows: AxisPlan
    cols: AxisPlan
    seamless: bool

    @property
    def height(self) -> int:
        return self.rows.length

    @property
    def width(self) -> int:
        return self.cols.length

    @property
    def tile_shape(self) -> tuple[int, int]:
        return self.rows.tile, self.cols.tile

    @property
    def count(self) -> int:
        return len(self.rows.starts) * len(self.cols.starts)

    @property
    def pad_mode(self) -> str:
        return "wrap" if self.seamless else "reflect"


@dataclass(frozen=True)
class Tile:
    """One tile of a grid: its row/column index and its origin in padded coordinates."""

    row: int
    col: int
    y: int
    x: int


def _round_up(value: int, multiple: int) -> int:
    return -(-value // multiple) * multiple


def plan_axis(length: int, *, tile: int, overlap: int, multiple_of: int = 1) -> AxisPlan:
    """Plan the tiles along one axis.

    ``tile`` is the largest tile side used when the axis needs several tiles (rounded up to a
    multiple of ``multiple_of``). An axis that fits in ``tile + overlap`` pixels (context
    included) gets one tile of just the size it needs, because one slightly larger tile costs
    less than two overlapping ones. Otherwise the axis gets the fewest tiles of side ``<= tile``
    that cover it with the requested overlap, shrunk to the smallest multiple of
    ``multiple_of`` that still covers it, so that the padding stays below ``n * multiple_of``.

    Raises:
        ValueError: for ``length < 1``, ``multiple_of < 1``, ``overlap < 0``, or an overlap that
            is more than half the tile (three tiles would then overlap).
    """
    if length < 1:
        raise ValueError(f"image side must be >= 1 pixel, got {length}")
    if multiple_of < 1:
        raise ValueError(f"multiple_of must be >= 1, got {multiple_of}")
    if overlap < 0:
        raise ValueError(f"overlap must be >= 0, got {overlap}")
    tile = _round_up(max(tile, 1), multiple_of)
    if 2 * overlap > tile:
        raise ValueError(f"overlap {overlap} must be at most half the tile size {tile}")
    band = overlap // 4
    needed = length + 2 * band
    if needed <= tile + overlap:
        count = 1
        size = _round_up(needed, multiple_of)
    else:
        count = math.ceil((needed - overlap) / (tile - overlap))
        # Smallest multiple of `multiple_of` such that `count` tiles at stride size - overlap
        # cover `needed`; it is <= tile by the choice of count, and >= 2 * overlap keeps
        # overlap regions of non-neighbouring tiles disjoint.
        size = _round_up(math.ceil((needed + (count - 1) * overlap) / count), multiple_of)
        size = max(size, _round_up(2 * overlap, multiple_of))
    padded = count * size - (count - 1) * overlap
    extra = padded - length - 2 * band
    before = band + extra // 2
    after = band + extra - extra // 2
    starts = tuple(k * (size - overlap) for k in range(count))
    return AxisPlan(length, size, overlap, band, before, after, starts)


def plan_tiles(
    height: int, width: int, *, tile: int, overlap: int, multiple_of: int = 1, seamless: bool = False
) -> TileGrid:
    """Plan the tile grid of an ``height x width`` image (see :func:`plan_axis` per axis).

    ``seamless=True`` pads by wrapping around (the image is one period of a tileable texture);
    otherwise the padding is a reflection.
    """
    rows = plan_axis(height, tile=tile, overlap=overlap, multiple_of=multiple_of)
    cols = plan_axis(width, tile=tile, overlap=overlap, multiple_of=multiple_of)
    return TileGrid(rows, cols, seamless)


def axis_weights(axis: AxisPlan) -> np.ndarray:
    """Blend weights of every tile along an axis.

    Returns:
        ``(n_tiles, tile)`` float64 array. Placed at their tiles' starts, the rows sum to exactly
        1 (up to rounding) at every padded position; see the module docstring for the layout.
    """
    n, size, overlap, band = len(axis.starts), axis.tile, axis.overlap, axis.band
    weights = np.ones((n, size), dtype=np.float64)
    ramp_len = overlap - 2 * band
    if n > 1 and overlap > 0:
        # Raised-cosine ramp sampled at pixel centres: rising part of the incoming tile.
        t = (np.arange(ramp_len) + 0.5) / ramp_len
        rise = np.sin(0.5 * np.pi * t) ** 2
        incoming = np.concatenate([np.zeros(band), rise, np.ones(band)])
        outgoing = 1.0 - incoming
        for k in range(n):
            if k > 0:
                weights[k, :overlap] = incoming
            if k < n - 1:
                weights[k, size - overlap:] = outgoing
    return weights


def tile_weights(grid: TileGrid, tile: Tile) -> tuple[np.ndarray, np.ndarray]:
    """The separable weights ``(tile_h,), (tile_w,)`` of one tile; its 2-D window is their outer product."""
    return axis_weights(grid.rows)[tile.row], axis_weights(grid.cols)[tile.col]


def source_indices(axis: AxisPlan, mode: str) -> np.ndarray:
    """For every padded position, the image pixel it shows: ``(padded,)`` int64.

    ``mode`` is a numpy padding mode (``reflect``, ``wrap``, ``symmetric``, ``edge``); numpy
    reflects repeatedly when the padding is wider than the image and repeats the pixel of a
    1-pixel side.
    """
    return np.pad(np.arange(axis.length), (axis.before, axis.after), mode=mode)


def iter_tiles(grid: TileGrid) -> Iterator[Tile]:
    """The grid's tiles in row-major order."""
    for r, y in enumerate(grid.rows.starts):
        for c, x in enumerate(grid.cols.starts):
            yield Tile(r, c, y, x)


def gather_tile(image: np.ndarray, grid: TileGrid, tile: Tile, indices: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Cut one tile out of the virtually padded image.

    Args:
        image: ``(H, W, C)``.
        indices: ``(source_indices(grid.rows, mode), source_indices(grid.cols, mode))``.

    Returns:
        ``(C, tile_h, tile_w)`` copy, same dtype as ``image`` (channels-first, ready for NCHW).
    """
    rows = indices[0][tile.y: tile.y + grid.rows.tile]
    cols = indices[1][tile.x: tile.x + grid.cols.tile]
    return np.ascontiguousarray(image[np.ix_(rows, cols)].transpose(2, 0, 1))


def _clip_to_image(axis: AxisPlan, start: int) -> tuple[int, int, int, int]:
    """(image_lo, image_hi, tile_lo, tile_hi) of the part of a tile at `start` inside the image."""
    lo = max(start, axis.before)
    hi = min(start + axis.tile, axis.before + axis.length)
    return lo - axis.before, hi - axis.before, lo - start, hi - start


def blend_tile(
    out: np.ndarray,
    grid: TileGrid,
    tile: Tile,
    values: np.ndarray,
    weights: tuple[np.ndarray, np.ndarray] | None = None,
) -> None:
    """Add one tile's weighted output into the ``(H, W, C)`` accumulator ``out`` (in place).

    Args:
        out: ``(H, W, C)`` accumulator, zero before the first tile.
        values: ``(C, tile_h, tile_w)`` tile output.
        weights: this tile's ``(wy, wx)``; computed from the grid when omitted.
    """
    wy, wx = weights if weights is not None else tile_weights(grid, tile)
    y0, y1, ty0, ty1 = _clip_to_image(grid.rows, tile.y)
    x0, x1, tx0, tx1 = _clip_to_image(grid.cols, tile.x)
    if y1 <= y0 or x1 <= x0:
        return
    window = (wy[ty0:ty1, None] * wx[None, tx0:tx1]).astype(out.dtype)
    out[y0:y1, x0:x1] += values[:, ty0:ty1, tx0:tx1].transpose(1, 2, 0) * window[..., None]


def blend_tiles(tile_outputs: dict[tuple[int, int], np.ndarray], grid: TileGrid) -> np.ndarray:
    """Blend all tile outputs, keyed by ``(row, col)``, into a new ``(H, W, C)`` float32 image."""
    first = next(iter(tile_outputs.values()))
    out = np.zeros((grid.height, grid.width, first.shape[0]), dtype=np.float32)
    for tile in iter_tiles(grid):
        blend_tile(out, grid, tile, tile_outputs[(tile.row, tile.col)])
    return out


def _ramp_span(axis: AxisPlan, k: int) -> tuple[int, int] | None:
    """Image columns ``[a, b)`` of the cross-fade ramp between tiles ``k`` and ``k + 1``, clipped."""
    lo = axis.starts[k + 1] + axis.band - axis.before
    hi = axis.starts[k + 1] + axis.overlap - axis.band - axis.before
    lo, hi = max(lo, 0), min(hi, axis.length)
    return (lo, hi) if hi > lo else None


def _solo_span(axis: AxisPlan, k: int) -> tuple[int, int] | None:
    """Image positions ``[a, b)`` of tile ``k`` outside its zero-weight bands, clipped."""
    n = len(axis.starts)
    lo = axis.starts[k] + (axis.band if k > 0 else 0) - axis.before
    hi = axis.starts[k] + axis.tile - (axis.band if k < n - 1 else 0) - axis.before
    lo, hi = max(lo, 0), min(hi, axis.length)
    return (lo, hi) if hi > lo else None


def overlap_means(values: np.ndarray, grid: TileGrid, tile: Tile) -> np.ndarray:
    """One tile's mean output over each ramp it shares with a neighbour.

    Args:
        values: ``(C, tile_h, tile_w)`` the tile's output.

    Returns:
        ``(4, C)`` float64: over the ramp with the tile to the left, right, above, below
        (``nan`` where there is no such neighbour or the ramp lies outside the image). The
        region of a pair is the same for both tiles: the ramp's columns (rows) times the rows
        (columns) the pair shares outside their zero-weight bands.
    """
    out = np.full((4, values.shape[0]), np.nan)
    rows, cols = grid.rows, grid.cols

    def mean(ys: tuple[int, int] | None, xs: tuple[int, int] | None) -> np.ndarray:
        if ys is None or xs is None:
            return np.full(values.shape[0], np.nan)
        y0, x0 = ys[0] + rows.before - tile.y, xs[0] + cols.before - tile.x
        y1, x1 = ys[1] + rows.before - tile.y, xs[1] + cols.before - tile.x
        return values[:, y0:y1, x0:x1].mean(axis=(1, 2), dtype=np.float64)

    if tile.col > 0:
        out[0] = mean(_solo_span(rows, tile.row), _ramp_span(cols, tile.col - 1))
    if tile.col < len(cols.starts) - 1:
        out[1] = mean(_solo_span(rows, tile.row), _ramp_span(cols, tile.col))
    if tile.row > 0:
        out[2] = mean(_ramp_span(rows, tile.row - 1), _solo_span(cols, tile.col))
    if tile.row < len(rows.starts) - 1:
        out[3] = mean(_ramp_span(rows, tile.row), _solo_span(cols, tile.col))
    return out


def solve_offsets(means: np.ndarray, *, prior: float = LEVEL_PRIOR, iterations: int = 500,
                  tolerance: float = 1e-9) -> np.ndarray:
    """Per-tile additive offsets that make neighbouring tiles agree on their shared ramps.

    Minimises, per channel, ``sum_pairs (m_a + o_a - m_b - o_b)² + prior * sum_k o_k²`` over
    the offsets ``o`` (``m_a``, ``m_b``: the two tiles' means over their shared ramp; pairs
    with a ``nan`` mean are left out) by conjugate gradients on the grid (the normal equations
    are a screened Poisson equation, symmetric positive definite for ``prior > 0``, with a
    condition number below ``(8 + prior) / prior`` whatever the grid's size, so it converges in
    some tens of iterations). With ``prior > 0`` the offsets sum to 0 over the grid: the photo's
    mean level stays the tiles'. ``tolerance``: stop when the residual's norm is below this
    fraction of the right-hand side's (per channel).

    Args:
        means: ``(rows, cols, 4, C)``: :func:`overlap_means` of every tile.
        prior: weight of the pull towards 0 (:data:`LEVEL_PRIOR`); must be > 0.

    Returns:
        ``(rows, cols, C)`` float64 offsets.
    """
    if prior <= 0:
        raise ValueError(f"prior must be > 0, got {prior}")
    means = np.asarray(means, np.float64)
    # Horizontal pairs (r, c)-(r, c+1): d = m_left's right-ramp mean - m_right's left-ramp mean.
    dh = means[:, :-1, 1] - means[:, 1:, 0]
    dv = means[:-1, :, 3] - means[1:, :, 2]
    wh, wv = np.isfinite(dh).astype(np.float64), np.isfinite(dv).astype(np.float64)
    dh, dv = np.nan_to_num(dh) * wh, np.nan_to_num(dv) * wv

    def apply(o: np.ndarray) -> np.ndarray:
        # (L + prior I) o, L the weighted grid Laplacian (pairs' residuals o_a - o_b).
        out = prior * o
        gh = wh * (o[:, :-1] - o[:, 1:])
        gv = wv * (o[:-1] - o[1:])
        out[:, :-1] += gh
        out[:, 1:] -= gh
        out[:-1] += gv
        out[1:] -= gv
        return out

    # Right-hand side: -(D^T d), with residual D o + d.
    b = np.zeros(means.shape[:2] + means.shape[3:])
    b[:, :-1] -= dh
    b[:, 1:] += dh
    b[:-1] -= dv
    b[1:] += dv
    o = np.zeros_like(b)
    r = b.copy()
    p = r.copy()
    rr = np.einsum("rkc,rkc->c", r, r)
    limit = tolerance ** 2 * max(float(np.max(rr)), 1e-300)
    for _ in range(iterations):
        if float(np.max(rr)) <= limit:
            break
        ap = apply(p)
        alpha = rr / np.maximum(np.einsum("rkc,rkc->c", p, ap), 1e-300)
        o += alpha * p
        r -= alpha * ap
        rr_new = np.einsum("rkc,rkc->c", r, r)
        p = r + (rr_new / np.maximum(rr, 1e-300)) * p
        rr = rr_new
    return o


def _image_weights(axis: AxisPlan) -> np.ndarray:
    """``(n_tiles, length)`` float32: every tile's blend weight at each image position."""
    weights = axis_weights(axis)
    full = np.zeros((len(axis.starts), axis.padded))
    for k, start in enumerate(axis.starts):
        full[k, start: start + axis.tile] = weights[k]
    return full[:, axis.before: axis.before + axis.length].astype(np.float32)


def offset_field(out: np.ndarray, grid: TileGrid, offsets: np.ndarray, *, rows_per_step: int = 256) -> None:
    """Add the blend of per-tile offsets, ``sum_k w_k(y, x) offsets[k]``, to ``out`` (in place).

    Args:
        out: ``(H, W, C)`` blended image.
        offsets: ``(rows, cols, C)`` from :func:`solve_offsets`.
    """
    wy, wx = _image_weights(grid.rows), _image_weights(grid.cols)
    # Columns first (rows x W x C is small), then the image rows a band at a time.
    wide = np.einsum("cx,rcC->rxC", wx, offsets.astype(np.float32))
    for y0 in range(0, grid.height, rows_per_step):
        y1 = min(y0 + rows_per_step, grid.height)
        out[y0:y1] += np.einsum("ry,rxC->yxC", wy[:, y0:y1], wide)


def _tile_input(image: np.ndarray, grid: TileGrid, tile: Tile, indices: tuple[np.ndarray, np.ndarray],
                extra: Callable[[np.ndarray, np.ndarray], np.ndarray] | None) -> np.ndarray:
    """One tile's network input: the photo's channels, then ``extra``'s (see :func:`tiled_inference`)."""
    pixels = gather_tile(image, grid, tile, indices)
    if extra is None:
        return pixels
    rows = indices[0][tile.y: tile.y + grid.rows.tile]
    cols = indices[1][tile.x: tile.x + grid.cols.tile]
    fields = np.asarray(extra(rows, cols), dtype=np.float32)
    if fields.ndim != 3 or fields.shape[1:] != pixels.shape[1:]:
        raise ValueError(f"extra channels have shape {fields.shape}, expected (C, {pixels.shape[1]}, {pixels.shape[2]})")
    return np.concatenate([pixels, fields])


def tiled_inference(
    image: np.ndarray,
    grid: TileGrid,
    infer: Callable[[np.ndarray], np.ndarray],
    *,
    out_channels: int,
    batch: int = 1,
    on_tile: Callable[[int, int], None] | None = None,
    extra: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    level: bool | Sequence[int] = False,
) -> np.ndarray:
    """Run ``infer`` over the grid's tiles in batches and blend the results.

    Args:
        image: ``(H, W, C_img)`` float32, already in the model's input domain.
        grid: from :func:`plan_tiles` with ``grid.height, grid.width == H, W``.
        infer: ``(B, C_in, tile_h, tile_w) float32 -> (B, out_channels, tile_h, tile_w)``;
            ``C_in`` is ``C_img`` plus ``extra``'s channels.
        out_channels: channels of ``infer``'s output.
        batch: tiles per ``infer`` call (memory grows linearly with it).
        on_tile: called as ``on_tile(done, total)`` after every batch.
        extra: input channels computed per tile instead of stored with the photo (fields of the
            pixel position, such as :func:`surfacenet_cli.light.light_field`):
            ``extra(rows, cols)`` gets the image row and column each tile pixel shows (``(tile_h,)``
            and ``(tile_w,)`` int64, the padding already applied) and returns
            ``(C_extra, tile_h, tile_w)`` float32, appended after the image's channels.
        level: level the tiles against each other before the blend (see the module docstring's
            *Levelling*): one offset per tile and channel from :func:`solve_offsets`, added
            through :func:`offset_field` after the last tile. ``True``: every channel; a sequence:
            those output channels only (the others are blended as they are).

    Returns:
        ``(H, W, out_channels)`` float32 blend of the tile outputs (a channels-last view of a
        channels-first buffer; ``np.ascontiguousarray`` it if needed).
    """
    if image.shape[:2] != (grid.height, grid.width):
        raise ValueError(f"image is {image.shape[:2]}, grid was planned for {(grid.height, grid.width)}")
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    mode = grid.pad_mode
    indices = (source_indices(grid.rows, mode), source_indices(grid.cols, mode))
    row_w, col_w = axis_weights(grid.rows), axis_weights(grid.cols)
    # Channels-first storage, returned as a channels-last view: tile outputs are (C, h, w), so
    # blending them into a (C, H, W) buffer runs over contiguous rows (several times faster).
    out = np.zeros((out_channels, grid.height, grid.width), dtype=np.float32).transpose(1, 2, 0)
    tiles = list(iter_tiles(grid))
    means = np.full((len(grid.rows.starts), len(grid.cols.starts), 4, out_channels), np.nan) if level else None
    done = 0
    for b0 in range(0, len(tiles), batch):
        chunk = tiles[b0: b0 + batch]
        inputs = np.stack([_tile_input(image, grid, t, indices, extra) for t in chunk]).astype(np.float32, copy=False)
        outputs = np.asarray(infer(inputs))
        expected = (len(chunk), out_channels, *grid.tile_shape)
        if outputs.shape != expected:
            raise ValueError(f"inference returned shape {outputs.shape}, expected {expected}")
        for t, values in zip(chunk, outputs, strict=True):
            blend_tile(out, grid, t, values, (row_w[t.row], col_w[t.col]))
            if means is not None:
                means[t.row, t.col] = overlap_means(values, grid, t)
        del inputs, outputs
        done += len(chunk)
        if on_tile is not None:
            on_tile(done, len(tiles))
    if means is not None and grid.count > 1:
        offsets = solve_offsets(means)
        if level is not True:
            keep = np.zeros(out_channels, bool)
            keep[list(level)] = True
            offsets[..., ~keep] = 0.0
        offset_field(out, grid, offsets)
    return out
