"""Fast, periodic (tileable) noise primitives for the procedural materials, numpy only.

Every field here is periodic over the square texture, so the materials tile seamlessly, and is
vectorised for speed (the generator must make at least 20 materials/s at 256² on one core):

- value noise = a small random grid upsampled with periodic cubic B-spline weights, written as two
  matrix products ``Wy @ G @ Wx.T`` (the weight matrices are cached per size and grid);
- Voronoi = a jittered grid searched over the 3×3 neighbourhood of each pixel's cell;
- blur = a Gaussian applied in the Fourier domain (periodic by construction).

Coordinates: arrays are ``(H, W)`` with row 0 at the top; ``u`` runs along columns and ``v`` along
rows, both in texture units ``[0, 1)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

__all__ = [
    "value_noise",
    "fbm",
    "ridged",
    "sample_periodic",
    "warp",
    "blur",
    "Voronoi",
    "voronoi",
    "smoothstep",
    "normalize01",
    "grid_uv",
]


@lru_cache(maxsize=256)
def _bspline_matrix(size: int, cells: int) -> np.ndarray:
    """``(size, cells)`` float32 weights of a periodic uniform cubic B-spline over ``cells`` knots.

    Row ``p`` holds the weights of the 4 grid values around pixel ``p``; each row sums to 1.
    """
    t = (np.arange(size, dtype=np.float64) + 0.5) * cells / size - 0.5
    i = np.floor(t).astype(np.int64)
    f = t - i
    # Uniform cubic B-spline basis (C2 continuous, so noise has no grid creases).
    w = np.stack(
        [
            (1 - f) ** 3 / 6,
            (3 * f**3 - 6 * f**2 + 4) / 6,
            (-3 * f**3 + 3 * f**2 + 3 * f + 1) / 6,
            f**3 / 6,
        ],
        axis=1,
    )
    m = np.zeros((size, cells), dtype=np.float64)
    rows = np.arange(size)
    for k in range(4):
        np.add.at(m, (rows, (i + k - 1) % cells), w[:, k])
    m.setflags(write=False)
    return m.astype(np.float32)


def value_noise(rng: np.random.Generator, size: int, cells: int | tuple[int, int]) -> np.ndarray:
    """Smooth periodic value noise.

    Args:
        rng: random source.
        size: output side in pixels.
        cells: grid cells per side, or ``(cells_v, cells_u)`` for anisotropic noise (more cells
            along ``v`` than ``u`` makes streaks along ``u``). Clamped to ``[1, size]``.

    Returns:
        ``(size, size)`` float32, roughly zero-mean with values within about ``[-0.5, 0.5]``.
    """
    cv, cu = (cells, cells) if isinstance(cells, int) else cells
    cv = int(min(max(cv, 1), size))
    cu = int(min(max(cu, 1), size))
    grid = rng.random((cv, cu), dtype=np.float32) - 0.5
    return _bspline_matrix(size, cv) @ grid @ _bspline_matrix(size, cu).T


def fbm(
    rng: np.random.Generator,
    size: int,
    cells: float | tuple[float, float],
    octaves: int = 4,
    persistence: float = 0.5,
    lacunarity: float = 2.0,
) -> np.ndarray:
    """Fractal sum of value-noise octaves, standardised.

    Args:
        cells: cells per side of the coarsest octave (or ``(v, u)`` pair, anisotropic).
        octaves: number of octaves; octaves finer than a pixel are clamped to it or skipped.
        persistence: amplitude ratio between successive octaves.
        lacunarity: frequency ratio between successive octaves.

    Returns:
        ``(size, size)`` float32 with mean 0 and standard deviation 1 (unless constant).
    """
    cv, cu = (cells, cells) if np.isscalar(cells) else cells
    out = np.zeros((size, size), dtype=np.float32)
    amp = 1.0
    for octave in range(octaves):
        if octave > 0 and min(cv, cu) > size * lacunarity:
            break  # the previous octave was already at pixel scale
        out += amp * value_noise(rng, size, (max(1, round(cv)), max(1, round(cu))))
        amp *= persistence
        cv *= lacunarity
        cu *= lacunarity
    out -= out.mean()
    std = out.std()
    if std > 1e-8:
        out /= std
    return out


def ridged(rng: np.random.Generator, size: int, cells: float, octaves: int = 4) -> np.ndarray:
    """Ridged noise ``1 - |fbm|`` rescaled to ``[0, 1]``: sharp crests, for veins and creases."""
    return normalize01(1.0 - np.abs(fbm(rng, size, cells, octaves)))


def sample_periodic(field: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Bilinear lookup of a periodic ``(H, W)`` or ``(H, W, C)`` field at fractional pixel positions.

    ``rows``/``cols`` are float arrays of one shape (pixel units, wrapped); returns that shape
    (plus ``C`` if the field has channels).
    """
    h, w = field.shape[:2]
    r0f = np.floor(rows)
    c0f = np.floor(cols)
    fr = (rows - r0f).astype(np.float32)
    fc = (cols - c0f).astype(np.float32)
    r0 = r0f.astype(np.intp) % h
    c0 = c0f.astype(np.intp) % w
    r1 = (r0 + 1) % h
    c1 = (c0 + 1) % w
    if field.ndim == 3:
        fr = fr[..., None]
        fc = fc[..., None]
    top = field[r0, c0] * (1 - fc) + field[r0, c1] * fc
    bottom = field[r1, c0] * (1 - fc) + field[r1, c1] * fc
    return top * (1 - fr) + bottom * fr


def warp(field: np.ndarray, du: np.ndarray, dv: np.ndarray) -> np.ndarray:
    """Domain warp: ``out[p] = field[p + (dv, du)]`` with ``du``/``dv`` in pixels (periodic)."""
    h, w = field.shape[:2]
    rows = np.arange(h, dtype=np.float32)[:, None] + dv
    cols = np.arange(w, dtype=np.float32)[None, :] + du
    return sample_periodic(field, rows, cols)


@lru_cache(maxsize=64)
def _gaussian_spectrum(size: int, sigma: float) -> np.ndarray:
    f = np.fft.fftfreq(size).astype(np.float32)
    fr = np.fft.rfftfreq(size).astype(np.float32)
    g = np.exp(-2.0 * (np.pi * sigma) ** 2 * (f[:, None] ** 2 + fr[None, :] ** 2))
    g.setflags(write=False)
    return g


def blur(field: np.ndarray, sigma: float) -> np.ndarray:
    """Periodic Gaussian blur of a square ``(N, N)`` field; ``sigma`` in pixels."""
    if sigma <= 0:
        return field
    size = field.shape[0]
    spec = np.fft.rfft2(field) * _gaussian_spectrum(size, round(float(sigma), 3))
    return np.fft.irfft2(spec, s=field.shape).astype(np.float32)


@dataclass(frozen=True)
class Voronoi:
    """Result of :func:`voronoi`, all ``(H, W)``.

    Attributes:
        f1: distance to the nearest feature point (texture units of one cell, i.e. 1 = a cell).
        f2: distance to the second nearest.
        cell: integer id of the nearest point's cell, in ``[0, cells**2)``.
        edge: ``(f2 - f1) / 2``, an approximation of the distance to the cell border.
    """

    f1: np.ndarray
    f2: np.ndarray
    cell: np.ndarray
    edge: np.ndarray


def grid_uv(size: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre texture coordinates ``u`` (columns, ``(1, W)``) and ``v`` (rows, ``(H, 1)``)."""
    c = (np.arange(size, dtype=np.float32) + 0.5) / size
    return c[None, :], c[:, None]


def voronoi(
    rng: np.random.Generator,
    size: int,
    cells: int,
    jitter: float = 1.0,
    du: np.ndarray | None = None,
    dv: np.ndarray | None = None,
) -> Voronoi:
    """Periodic Voronoi (Worley) cells on a jittered ``cells × cells`` grid.

    Args:
        cells: grid cells per side (feature points = ``cells**2``).
        jitter: 0 = regular grid, 1 = a point anywhere in its cell.
        du, dv: optional ``(H, W)`` domain warp in texture units (irregular cell borders).
    """
    u, v = grid_uv(size)
    u = np.broadcast_to(u * cells, (size, size))
    v = np.broadcast_to(v * cells, (size, size))
    if du is not None:
        u = u + du * cells
    if dv is not None:
        v = v + dv * cells
    iu = np.floor(u).astype(np.int32)
    iv = np.floor(v).astype(np.int32)
    fu = (u - iu).astype(np.float32)
    fv = (v - iv).astype(np.float32)
    iu %= cells
    iv %= cells
    pts = (0.5 + jitter * (rng.random((2, cells * cells), dtype=np.float32) - 0.5)).astype(np.float32)
    # Running nearest/second-nearest over the 3x3 neighbourhood (cheaper than sorting 9 planes).
    f1 = np.full((size, size), np.inf, dtype=np.float32)
    f2 = np.full((size, size), np.inf, dtype=np.float32)
    cell = np.zeros((size, size), dtype=np.int32)
    for oy in (-1, 0, 1):
        row = ((iv + oy) % cells) * cells
        for ox in (-1, 0, 1):
            ids = row + (iu + ox) % cells
            dx = np.take(pts[0], ids)
            dx += ox
            dx -= fu
            dy = np.take(pts[1], ids)
            dy += oy
            dy -= fv
            d = dx * dx
            d += dy * dy
            closer = d < f1
            np.minimum(f2, d, out=f2)
            np.copyto(f2, f1, where=closer)
            np.copyto(f1, d, where=closer)
            np.copyto(cell, ids, where=closer)
    f1 = np.sqrt(f1)
    f2 = np.sqrt(f2)
    return Voronoi(f1=f1, f2=f2, cell=cell, edge=(f2 - f1) * 0.5)


def smoothstep(edge0: float | np.ndarray, edge1: float | np.ndarray, x: np.ndarray) -> np.ndarray:
    """Hermite step from 0 at ``edge0`` to 1 at ``edge1`` (float32)."""
    t = np.clip((x - edge0) / (np.asarray(edge1) - edge0 + 1e-12), 0.0, 1.0)
    return (t * t * (3.0 - 2.0 * t)).astype(np.float32)


def normalize01(x: np.ndarray) -> np.ndarray:
    """Rescale to ``[0, 1]`` (a constant field maps to 0)."""
    lo = x.min()
    span = x.max() - lo
    return ((x - lo) / span).astype(np.float32) if span > 1e-12 else np.zeros_like(x, dtype=np.float32)
