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

Tilt: the mean slope is removed first, in both cases, so the height has no overall ramp. The
periodic integration cannot hold a ramp anyway (the mean slope is its DC term); for the mirrored
one the reason is that the photographed surface is flat by assumption, so a mean slope is a bias
of the estimated normals, and a bias of 1 degree over a 2048-pixel photo would be a 36-pixel
ramp, swamping the relief (and, the slope jumping at the mirror lines, ringing at the borders).

The result has zero mean. The transforms run in bands of rows and columns and the extended
domain is never stored whole: the peak is about 30 bytes per map pixel mirrored, 16
seamless, besides the normal map (a 4096² map: ~0.5 GB).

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


# Rows / columns transformed at a time: every temporary of the FFTs stays band-sized (numpy's
# FFTs use several times their output in working memory), so the peak is a few map-sized arrays.
_BAND = 128


def _row_spectra(slope: np.ndarray, sign: float, extend: bool) -> np.ndarray:
    """Real FFT of every row of ``slope - mean(slope)``, each row first extended by its mirror
    image times ``sign`` when ``extend``."""
    h, w = slope.shape
    cols = 2 * w if extend else w
    mean = np.float32(slope.mean(dtype=np.float64))
    out = np.empty((h, cols // 2 + 1), np.complex64)
    for top in range(0, h, _BAND):
        rows = slope[top: top + _BAND] - mean
        if extend:
            rows = np.concatenate([rows, sign * rows[:, ::-1]], axis=1)
        out[top: top + _BAND] = np.fft.rfft(rows, axis=1)
    return out


def integrate_slopes(p: np.ndarray, q: np.ndarray, *, seamless: bool) -> np.ndarray:
    """Least-squares height of the slopes ``p = dz/dcol``, ``q = dz/drow`` (Frankot-Chellappa).

    Args:
        p, q: ``(H, W)`` slopes in pixel pitches.
        seamless: periodic domain (the height tiles); else mirror-extended (module docstring).

    Returns:
        ``(H, W)`` float32 height in pixel pitches, zero mean, without the mean slope (the
        least-squares height of ``p - mean(p)``, ``q - mean(q)``; module docstring).
    """
    p = np.asarray(p, np.float32)
    q = np.asarray(q, np.float32)
    if p.ndim != 2 or p.shape != q.shape:
        raise ValueError(f"slopes must be two (H, W) arrays of one shape, got {p.shape} and {q.shape}")
    h, w = p.shape
    extend = not seamless
    rows, cols = (2 * h, 2 * w) if extend else (h, w)
    wx = _frequencies(cols, real=True)
    wy = _frequencies(rows, real=False)[:, None]

    # The 2-D transform is done as row FFTs, then per band of columns: column FFTs, the
    # Frankot-Chellappa division, and the inverse column FFTs; last the inverse row FFTs. The
    # mirror extension is built on the fly: z even about both borders means the column slope p
    # is odd across the left/right mirror and even across the top/bottom one, q the other way
    # round; and the bottom half of an extended column is the top half reversed, times that sign.
    p_rows = _row_spectra(p, -1.0, extend)
    q_rows = _row_spectra(q, 1.0, extend)
    for left in range(0, p_rows.shape[1], _BAND):
        band = slice(left, left + _BAND)
        p_block, q_block = p_rows[:, band], q_rows[:, band]
        if extend:
            p_block = np.concatenate([p_block, p_block[::-1]], axis=0)
            q_block = np.concatenate([q_block, -q_block[::-1]], axis=0)
        spectrum = np.fft.fft(p_block, axis=0) * wx[band]
        spectrum += np.fft.fft(q_block, axis=0) * wy
        denominator = wx[band] * wx[band] + wy * wy
        denominator[denominator == 0] = np.inf  # DC (and all-Nyquist) bins: no slope, height 0
        spectrum *= -1j
        spectrum /= denominator
        # Only the top rows of the extended domain are kept; they overwrite p's row spectra.
        p_rows[:, band] = np.fft.ifft(spectrum, axis=0)[:h]
    del q_rows
    z = np.empty((h, w), np.float32)
    for top in range(0, h, _BAND):
        z[top: top + _BAND] = np.fft.irfft(p_rows[top: top + _BAND], n=cols, axis=1)[:, :w]
    z -= np.float32(z.mean(dtype=np.float64))
    return z


def height_from_normals(normal: np.ndarray, *, seamless: bool) -> np.ndarray:
    """Height map of a unit normal map: :func:`slopes_from_normals` then :func:`integrate_slopes`.

    Args:
        normal: ``(H, W, 3)`` unit normals, OpenGL convention (+Y up).
        seamless: the map tiles (periodic integration), else mirror-extended.

    Returns:
        ``(H, W)`` float32 height in pixel pitches, zero mean, no overall tilt.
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
