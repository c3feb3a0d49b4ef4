"""Height from a normal map: Frankot-Chellappa integration in the Fourier domain.

Slopes from normals
-------------------
A surface ``z(x, y)`` has the normal ``(-dz/dx, -dz/dy, 1)`` (up to length), so with the
OpenGL (+Y up) unit normals of :mod:`surfacenet_cli.conventions`

    dz/dx = -nx / nz,      dz/dy = -ny / nz,

in units of the pixel pitch (one pixel across, ``z`` in the same unit). Image rows run down
(row 0 is the top) while +Y points up, so along rows ``dz/drow = +ny / nz``. ``nz`` is taken
as at least :data:`MIN_NZ` so that grazing normals give steep, not infinite, slopes.

Integration (Frankot & Chellappa 1988)
--------------------------------------
Of all periodic heights on the domain, the one whose gradient is closest in least squares to
the slopes ``(p, q)``: with the spectral derivative ``i w`` on each axis,

    Z(u, v) = -i (wx P + wy Q) / (wx**2 + wy**2),      Z(0, 0) = 0,

where ``P`` and ``Q`` are the 2-D DFTs of ``p`` and ``q`` (real FFTs, float32). The Nyquist
frequency of an even-sized axis has no derivative on a sampled grid, so its ``w`` is 0 there.
A normal map that is no exact gradient (any estimated one) gets the nearest height that is.

* Seamless (``--seamless``): the map is periodic, the domain is the map itself and the height
  tiles too.
* Otherwise the slopes are mirror-extended to ``2H x 2W`` first (the height reflected about
  each border, so ``p`` changes sign across the left/right mirrors and ``q`` across the
  top/bottom ones), and the top-left quarter is kept: the borders do not wrap into each other,
  and a ramp across the photo stays a ramp instead of becoming a sawtooth. (This is the
  Neumann-boundary, DCT form of the method, computed with FFTs.)

The result has zero mean. Cost: two real FFTs of the (extended) domain, about 50 bytes per
pixel of the map at the peak in the mirrored case (a 4096² photo: ~0.8 GB).

Scale and storage
-----------------
:func:`normalise_height` maps ``z`` onto [0, 1]: ``value = (z - offset) / scale`` with
``offset = min z`` and ``scale = max z - min z`` (pixel pitches); a flat map is 0.5 with
scale 0. The capture writes ``scale`` and ``offset`` into the file's metadata
(:data:`~surfacenet_cli.conventions.HEIGHT_SCALE_KEY`, ``..._OFFSET_KEY``), so
``z = value * scale + offset`` recovers the height in pixel pitches; in world units it is that
times the size of one pixel on the surface.

Numpy only: part of the capture path.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "MIN_NZ",
    "slopes_from_normals",
    "integrate_slopes",
    "height_from_normals",
    "normalise_height",
]

#: Smallest ``nz`` used for the slopes: at most 20 pixel pitches of rise per pixel (87 degrees).
MIN_NZ = 0.05


def slopes_from_normals(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(dz/dcol, dz/drow)`` of a unit normal map (OpenGL, +Y up), float32, pixel pitches.

    Args:
        normal: ``(H, W, 3)`` unit normals, +Y up (towards row 0).

    Returns:
        ``(p, q)``, each ``(H, W)`` float32: ``p = -nx / nz`` (along columns, to the right) and
        ``q = +ny / nz`` (along rows, downwards), with ``nz`` at least :data:`MIN_NZ`.
    """
    n = np.asarray(normal)
    if n.ndim != 3 or n.shape[2] != 3:
        raise ValueError(f"normal map must be (H, W, 3), got shape {n.shape}")
    nz = np.maximum(n[..., 2].astype(np.float32), MIN_NZ)
    p = -n[..., 0].astype(np.float32) / nz
    q = n[..., 1].astype(np.float32) / nz
    return p, q


def _frequencies(size: int, real: bool) -> np.ndarray:
    """Angular frequencies of an FFT axis, 0 at the Nyquist bin of an even ``size``."""
    w = 2.0 * np.pi * (np.fft.rfftfreq(size) if real else np.fft.fftfreq(size))
    if size % 2 == 0:
        w[size // 2] = 0.0
    return w.astype(np.float32)


def _mirror(a: np.ndarray, flip_cols: float, flip_rows: float) -> np.ndarray:
    """``(2H, 2W)`` mirror extension of ``a``; the mirrored copies are multiplied by the signs."""
    h, w = a.shape
    out = np.empty((2 * h, 2 * w), np.float32)
    out[:h, :w] = a
    out[:h, w:] = flip_cols * a[:, ::-1]
    out[h:, :w] = flip_rows * a[::-1, :]
    out[h:, w:] = flip_cols * flip_rows * a[::-1, ::-1]
    return out


def integrate_slopes(p: np.ndarray, q: np.ndarray, *, seamless: bool) -> np.ndarray:
    """Least-squares height of the slopes ``p = dz/dcol``, ``q = dz/drow`` (Frankot-Chellappa).

    Args:
        p, q: ``(H, W)`` slopes in pixel pitches.
        seamless: periodic domain (the height tiles); else mirror-extended (module docstring).

    Returns:
        ``(H, W)`` float32 height in pixel pitches, zero mean.
    """
    p = np.asarray(p, np.float32)
    q = np.asarray(q, np.float32)
    if p.ndim != 2 or p.shape != q.shape:
        raise ValueError(f"slopes must be two (H, W) arrays of one shape, got {p.shape} and {q.shape}")
    h, w = p.shape
    if not seamless:
        # z even about both borders: its column slope is odd across the left/right mirror,
        # its row slope odd across the top/bottom one.
        p = _mirror(p, -1.0, 1.0)
        q = _mirror(q, 1.0, -1.0)
    rows, cols = p.shape
    wx = _frequencies(cols, real=True)[None, :]
    wy = _frequencies(rows, real=False)[:, None]
    # Transform one slope at a time and accumulate into the first spectrum, so at most two
    # spectra and one extended slope array are alive at once.
    spectrum = np.fft.rfft2(p)
    del p
    spectrum *= wx
    q_spectrum = np.fft.rfft2(q)
    del q
    q_spectrum *= wy
    spectrum += q_spectrum
    del q_spectrum
    denominator = wx * wx + wy * wy
    denominator[denominator == 0] = np.inf  # DC (and all-Nyquist) bins: no slope, height 0
    spectrum *= -1j
    spectrum /= denominator
    z = np.fft.irfft2(spectrum, s=(rows, cols)).astype(np.float32, copy=False)
    z = np.ascontiguousarray(z[:h, :w])
    z -= z.mean(dtype=np.float64)
    return z


def height_from_normals(normal: np.ndarray, *, seamless: bool) -> np.ndarray:
    """Height map of a unit normal map: :func:`slopes_from_normals` then :func:`integrate_slopes`.

    Args:
        normal: ``(H, W, 3)`` unit normals, OpenGL convention (+Y up).
        seamless: the map tiles (periodic integration), else mirror-extended.

    Returns:
        ``(H, W)`` float32 height in pixel pitches, zero mean.
    """
    p, q = slopes_from_normals(normal)
    return integrate_slopes(p, q, seamless=seamless)


def normalise_height(z: np.ndarray) -> tuple[np.ndarray, float, float]:
    """``(value, scale, offset)`` with ``value`` in [0, 1] and ``z = value * scale + offset``.

    ``offset = min z``, ``scale = max z - min z``; a flat ``z`` (range below 1e-6 pixel
    pitches) gives ``value = 0.5``, ``scale = 0`` and ``offset = mean z``.

    Returns:
        ``value`` of ``z``'s shape, float32; ``scale`` and ``offset`` as Python floats.
    """
    z = np.asarray(z, np.float32)
    low, high = float(z.min()), float(z.max())
    scale = high - low
    if not np.isfinite(scale):
        raise ValueError("height has NaN or infinite values")
    if scale < 1e-6:
        return np.full(z.shape, 0.5, np.float32), 0.0, float(z.mean(dtype=np.float64))
    value = (z - np.float32(low)) * np.float32(1.0 / scale)
    np.clip(value, 0.0, 1.0, out=value)
    return value, scale, low
