"""Multi-scale capture: normals from a pyramid of passes over the photo at coarser scales.

A model trained on relief 5-20 px wide sees a 2048² photo of an embossed panel (relief 50-200 px
wide) as almost flat: its full-resolution tiles only contain a slope, not a bump. Running it
also on the photo downsampled by 2, 4, ... shows it the large relief at the width it knows.
This module holds the pure pieces of that; :func:`surfacenet_cli.capture.estimate_maps` runs
the passes (``scales=``).

Scales
    ``scales = (1, s_1, ..., s_n)``, increasing integers, 1 first (:func:`parse_scales`). Pass
    ``k`` sees the photo at ``(round(H / s_k), round(W / s_k))`` (:func:`pyramid_shapes`, at
    least one pixel), each level an *area average* of the previous one in linear light, as a
    lower-resolution camera would have integrated it (:func:`area_resize`; box boundaries may
    fall between pixels, so any size and any integer scale works).

The blend (normals only)
    Each pass's unit normals ``n = (x, y, z)`` become slopes ``g = (x, y) / z``
    (:func:`normals_to_slopes`; ``z`` is floored at :data:`MIN_Z`, tilts beyond ~87° are
    clamped). Slopes are the gradient of the height, so they can be added: a band split of the
    slopes is a band split of the relief. Coarse to fine, on each level's own grid
    (:func:`blend_slopes`)::

        R_n = G_n
        R_k = G_k + Up_{k+1 -> k}( B( R_{k+1} - Down_{k -> k+1}(G_k) ) )

    ``Down`` is the same area average that made the photos, ``Up`` bilinear interpolation (pixel
    centres aligned, edges held, or wrapped around with ``seamless``), ``B`` the 5-tap binomial
    blur ``[1, 4, 6, 4, 1] / 16`` on the coarse grid. So level ``k``'s detail (``G_k`` minus
    its own low band) is kept and its low band is replaced by the coarser result: the
    full-resolution pass gives the fine detail, each coarser pass the band below it, the
    coarsest pass everything below its resolution - a Laplacian pyramid whose bands come from
    different passes. ``B`` hands the coarse grid's top octave (2-4 coarse pixels) mostly back
    to the finer pass: that is where a network's checkerboard artifacts sit, which upsampled
    would print an 8-16 px grid on the map (measured on the shipped model: 4-5x weaker with
    ``B``). ``R_0`` is renormalised to unit normals (:func:`slopes_to_normals`).

    Properties: where the passes agree (``G_{k+1} = Down(G_k)``, e.g. a per-pixel model that
    is linear in the photo, with sizes divisible by the scales) the result is the
    full-resolution normal exactly; a constant photo gives the same normals at every scale
    setting; a fine pass that sees no slope and a coarse pass that sees a tilt give the tilt
    (bilinearly upsampled); with ``seamless`` the result is as tileable as the passes.

Other maps
    Diffuse, roughness and specular stay those of the full-resolution pass: they are
    per-pixel properties whose coarse estimates would only blur them, and the point of the
    coarse passes is to take relief *out* of them into the normals, which only a better
    normal estimate (here) can do.

Memory
    The coarse photos and passes are ``1 / s²`` of the photo; the blend's full-resolution
    temporaries are two 2-channel float32 maps (32 MB each at 2048²) on top of the full pass.

Numpy-only: part of the capture path.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = [
    "MIN_Z",
    "MAX_SCALE",
    "parse_scales",
    "check_scales",
    "pyramid_shapes",
    "area_operator",
    "bilinear_operator",
    "binomial_operator",
    "apply_operator",
    "area_resize",
    "bilinear_resize",
    "smooth",
    "normals_to_slopes",
    "slopes_to_normals",
    "blend_slopes",
    "blend_normals",
]

#: Floor on a normal's z before it becomes a slope ``(x, y) / z`` (slope <= 20, tilt <= ~87°).
MIN_Z = 0.05

#: Largest scale accepted (a 1/64 photo of a 2048² panel is 32² pixels).
MAX_SCALE = 64

#: An operator along one axis: ``(index, weight)``, both ``(n_out, taps)``; output ``i`` is
#: ``sum_t weight[i, t] * input[index[i, t]]``.
Operator = tuple[np.ndarray, np.ndarray]


def check_scales(scales: Sequence[int]) -> tuple[int, ...]:
    """Validate a scale tuple: integers, strictly increasing, starting at 1, at most :data:`MAX_SCALE`.

    Raises:
        ValueError: saying what is wrong, in one line.
    """
    values = tuple(scales)
    if not values:
        raise ValueError("no scale given; use for example 1 or 1,2,4")
    if any(isinstance(s, bool) or not isinstance(s, (int, np.integer)) for s in values):
        raise ValueError(f"scales must be integers, got {values}")
    values = tuple(int(s) for s in values)
    if values[0] != 1:
        raise ValueError(f"scales must start with 1 (the full-resolution pass), got {','.join(map(str, values))}")
    if any(b <= a for a, b in zip(values, values[1:], strict=False)):
        raise ValueError(f"scales must be strictly increasing, got {','.join(map(str, values))}")
    if values[-1] > MAX_SCALE:
        raise ValueError(f"scales must be at most {MAX_SCALE}, got {values[-1]}")
    return values


def parse_scales(text: str) -> tuple[int, ...]:
    """``"1,2,4"`` -> ``(1, 2, 4)``; the order given does not matter, 1 must be among them.

    Raises:
        ValueError: not comma-separated integers, a duplicate, no 1, or a scale over :data:`MAX_SCALE`.
    """
    parts = [p.strip() for p in text.split(",") if p.strip()]
    try:
        values = [int(p) for p in parts]
    except ValueError:
        raise ValueError(f"scales must be comma-separated integers, for example 1,2,4; got {text!r}") from None
    if len(set(values)) != len(values):
        raise ValueError(f"scales must not repeat, got {text!r}")
    values.sort()
    if values and values[0] < 1:
        raise ValueError(f"scales must be >= 1, got {text!r}")
    if values and values[0] != 1:
        raise ValueError(f"scales must include 1 (the full-resolution pass), got {text!r}")
    return check_scales(values)


def pyramid_shapes(height: int, width: int, scales: Sequence[int]) -> list[tuple[int, int]]:
    """``(round(H / s), round(W / s))`` per scale, each side at least 1 pixel."""
    return [(max(1, round(height / s)), max(1, round(width / s))) for s in check_scales(scales)]


def area_operator(n_in: int, n_out: int) -> Operator:
    """Box-filter resampling ``n_in -> n_out`` pixels: output ``i`` averages input ``[i p, (i + 1) p)``, ``p = n_in / n_out``.

    Fractional boxes weigh their partial pixels by the covered fraction; every row of weights
    sums to 1 (a constant stays constant). Meant for ``n_out <= n_in``.
    """
    p = n_in / n_out
    lo = np.arange(n_out) * p
    hi = lo + p
    first = np.floor(lo).astype(np.int64)
    taps = int(np.max(np.ceil(hi - 1e-9).astype(np.int64) - first))
    index = first[:, None] + np.arange(taps)[None, :]
    cover = np.minimum(hi[:, None], index + 1.0) - np.maximum(lo[:, None], index.astype(np.float64))
    weight = np.clip(cover, 0.0, None)
    weight /= weight.sum(axis=1, keepdims=True)
    return np.minimum(index, n_in - 1), weight.astype(np.float32)


def bilinear_operator(n_in: int, n_out: int, *, wrap: bool = False) -> Operator:
    """Linear interpolation ``n_in -> n_out`` with pixel centres aligned (``u = (i + 0.5) n_in / n_out - 0.5``).

    Beyond the first and last input centre the edge value is held (``wrap=False``) or the
    input is continued periodically (``wrap=True``: a tileable map stays tileable).
    """
    u = (np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5
    i0 = np.floor(u).astype(np.int64)
    frac = u - i0
    index = np.stack([i0, i0 + 1], axis=1)
    weight = np.stack([1.0 - frac, frac], axis=1)
    index = np.mod(index, n_in) if wrap else np.clip(index, 0, n_in - 1)
    return index, weight.astype(np.float32)


def binomial_operator(n: int, *, wrap: bool = False) -> Operator:
    """The 5-tap binomial low-pass ``[1, 4, 6, 4, 1] / 16`` on ``n`` pixels (edges held, or wrapped)."""
    offsets = np.arange(-2, 3)
    index = np.arange(n)[:, None] + offsets[None, :]
    index = np.mod(index, n) if wrap else np.clip(index, 0, n - 1)
    weight = np.broadcast_to(np.array([1, 4, 6, 4, 1], np.float32) / 16, index.shape)
    return index, np.ascontiguousarray(weight)


def apply_operator(x: np.ndarray, op: Operator, axis: int) -> np.ndarray:
    """Apply a one-axis operator along ``axis`` (0 or 1) of an ``(H, W, C)`` array: a new float32 array."""
    index, weight = op
    x = np.moveaxis(x, axis, 0)
    out = np.zeros((index.shape[0], *x.shape[1:]), np.float32)
    shape = (-1,) + (1,) * (x.ndim - 1)
    for t in range(index.shape[1]):
        out += x[index[:, t]] * weight[:, t].reshape(shape)
    return np.moveaxis(out, 0, axis)


def area_resize(x: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Area-average ``(H, W, C)`` down to ``shape`` (see :func:`area_operator`); float32."""
    rows = apply_operator(x, area_operator(x.shape[0], shape[0]), 0)
    return np.ascontiguousarray(apply_operator(rows, area_operator(x.shape[1], shape[1]), 1))


def bilinear_resize(x: np.ndarray, shape: tuple[int, int], *, wrap: bool = False) -> np.ndarray:
    """Bilinearly resample ``(H, W, C)`` to ``shape`` (see :func:`bilinear_operator`); float32."""
    rows = apply_operator(x, bilinear_operator(x.shape[0], shape[0], wrap=wrap), 0)
    return np.ascontiguousarray(apply_operator(rows, bilinear_operator(x.shape[1], shape[1], wrap=wrap), 1))


def normals_to_slopes(normal: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` unit normals -> ``(H, W, 2)`` float32 slopes ``(x, y) / max(z, MIN_Z)``."""
    z = np.maximum(normal[..., 2:3], np.float32(MIN_Z))
    return (normal[..., :2] / z).astype(np.float32)


def slopes_to_normals(slopes: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``(H, W, 2)`` slopes -> ``(H, W, 3)`` unit normals ``(gx, gy, 1) / |(gx, gy, 1)|`` (into ``out`` if given)."""
    if out is None:
        out = np.empty((*slopes.shape[:2], 3), np.float32)
    inv = 1.0 / np.sqrt(1.0 + np.einsum("...c,...c->...", slopes, slopes, dtype=np.float64))
    out[..., :2] = slopes * inv[..., None]
    out[..., 2] = inv
    return out


def smooth(x: np.ndarray, *, wrap: bool = False) -> np.ndarray:
    """Separable :func:`binomial_operator` blur of ``(H, W, C)``; float32."""
    rows = apply_operator(x, binomial_operator(x.shape[0], wrap=wrap), 0)
    return np.ascontiguousarray(apply_operator(rows, binomial_operator(x.shape[1], wrap=wrap), 1))


def blend_slopes(levels: Sequence[np.ndarray], *, wrap: bool = False) -> np.ndarray:
    """Laplacian-pyramid blend of per-level slopes (module docstring): ``R_0``, float32 ``(H, W, 2)``.

    Args:
        levels: ``G_0`` (full resolution) to ``G_n`` (coarsest), each ``(h_k, w_k, 2)`` with
            ``h_k, w_k`` from :func:`pyramid_shapes` (non-increasing).
        wrap: periodic upsampling (seamless maps).
    """
    result = np.asarray(levels[-1], np.float32)
    for fine in reversed(levels[:-1]):
        coarse_shape = result.shape[:2]
        residual = result - area_resize(fine, coarse_shape)
        # Damp the coarse pass's top octave (its 2-4 px periods): a model's own checkerboard
        # artifacts live there, and upsampled 2-4x they would print an 8-16 px grid on the map.
        residual = smooth(residual, wrap=wrap)
        result = fine + bilinear_resize(residual, fine.shape[:2], wrap=wrap)
    return result


#: Output rows of the full-resolution blend step processed at a time (bounds its temporaries).
_ROWS = 256


def blend_normals(levels: Sequence[np.ndarray], *, wrap: bool = False, out: np.ndarray | None = None) -> np.ndarray:
    """Unit normals of all passes (full resolution first) -> blended ``(H, W, 3)`` unit normals.

    The same result as ``slopes_to_normals(blend_slopes(slopes of levels))``, but the last,
    full-resolution step runs in bands of rows, so its temporaries beyond the fine slopes are
    band-sized.

    ``out``: where to write them (may be ``levels[0]`` itself: each band is read before it is
    written). A single level is returned unchanged (``out`` filled with it).
    """
    if len(levels) == 1:
        if out is None:
            return levels[0]
        out[...] = levels[0]
        return out
    fine = normals_to_slopes(levels[0])
    height, width = fine.shape[:2]
    coarse = blend_slopes([normals_to_slopes(n) for n in levels[1:]], wrap=wrap)
    residual = smooth(coarse - area_resize(fine, coarse.shape[:2]), wrap=wrap)
    del coarse
    # Columns first, on the coarse rows (small); then the rows, band by band.
    wide = apply_operator(residual, bilinear_operator(residual.shape[1], width, wrap=wrap), 1)
    index, weight = bilinear_operator(residual.shape[0], height, wrap=wrap)
    if out is None:
        out = np.empty((height, width, 3), np.float32)
    for r0 in range(0, height, _ROWS):
        r1 = min(r0 + _ROWS, height)
        band = fine[r0:r1]
        for t in range(index.shape[1]):
            band += wide[index[r0:r1, t]] * weight[r0:r1, t, None, None]
        slopes_to_normals(band, out=out[r0:r1])
    return out
