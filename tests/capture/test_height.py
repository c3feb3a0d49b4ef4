"""surfacenet_cli.height: Frankot-Chellappa height from normals, against analytic height fields."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from surfacenet_cli import io as sio
from surfacenet_cli.conventions import HEIGHT_OFFSET_KEY, HEIGHT_SCALE_KEY
from surfacenet_cli.height import (
    MIN_NZ,
    height_from_normals,
    integrate_slopes,
    normalise_height,
    slopes_from_normals,
)


def exact_normals(dz_drow: np.ndarray, dz_dcol: np.ndarray) -> np.ndarray:
    """Unit OpenGL normals of a height field from its derivatives along rows (down) and columns.

    +Y is up, so dz/dy = -dz/drow, and n ~ (-dz/dx, -dz/dy, 1) = (-dz/dcol, +dz/drow, 1).
    """
    n = np.stack([-dz_dcol, dz_drow, np.ones_like(dz_dcol)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def sinusoids(h: int, w: int):
    """A periodic field (whole periods on the map) and its exact derivatives, float64."""
    r, c = np.mgrid[0:h, 0:w].astype(np.float64)
    a = 2 * np.pi * (2 * c / w)
    b = 2 * np.pi * (3 * r / h + c / w)
    z = 3.0 * np.sin(a) + 2.0 * np.cos(b)
    dz_dcol = 3.0 * np.cos(a) * 2 * np.pi * 2 / w - 2.0 * np.sin(b) * 2 * np.pi / w
    dz_drow = -2.0 * np.sin(b) * 2 * np.pi * 3 / h
    return z, dz_drow, dz_dcol


def bumps_and_tilt(h: int, w: int):
    """Gaussian bumps (one cut by the border) on a tilted plane: not periodic. Float64."""
    r, c = np.mgrid[0:h, 0:w].astype(np.float64)
    z = 0.05 * c + 0.03 * r
    dz_drow = np.full_like(r, 0.03)
    dz_dcol = np.full_like(c, 0.05)
    for r0, c0, sigma, amplitude in ((0.3 * h, 0.3 * w, 8, 5), (0.7 * h, 0.7 * w, 12, -4), (0.5 * h, 0.15 * w, 5, 3)):
        g = amplitude * np.exp(-((r - r0) ** 2 + (c - c0) ** 2) / (2 * sigma**2))
        z += g
        dz_drow += -g * (r - r0) / sigma**2
        dz_dcol += -g * (c - c0) / sigma**2
    return z, dz_drow, dz_dcol


def untilted(z: np.ndarray, dz_drow: np.ndarray, dz_dcol: np.ndarray) -> np.ndarray:
    """``z`` less the plane of its mean sampled slopes, and less its mean: what integration returns."""
    r, c = np.mgrid[0:z.shape[0], 0:z.shape[1]]
    flat = z - dz_dcol.mean() * c - dz_drow.mean() * r
    return flat - flat.mean()


def textbook_mirrored_fc(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Reference: explicit 2H x 2W mirror extension and one complex float64 FFT (no banding)."""
    h, w = p.shape
    p, q = p - p.mean(), q - q.mean()
    pe = np.block([[p, -p[:, ::-1]], [p[::-1], -p[::-1, ::-1]]])
    qe = np.block([[q, q[:, ::-1]], [-q[::-1], -q[::-1, ::-1]]])
    wy = 2 * np.pi * np.fft.fftfreq(2 * h)[:, None]
    wx = 2 * np.pi * np.fft.fftfreq(2 * w)[None, :]
    wy[h] = 0  # Nyquist
    wx[:, w] = 0
    d = wx**2 + wy**2
    d[d == 0] = np.inf
    z = np.fft.ifft2(-1j * (wx * np.fft.fft2(pe) + wy * np.fft.fft2(qe)) / d).real[:h, :w]
    return z - z.mean()


@pytest.mark.parametrize("h, w", [(64, 96), (63, 97), (128, 40)])
def test_periodic_field_is_recovered_under_seamless(h, w):
    z, dz_drow, dz_dcol = sinusoids(h, w)
    got = height_from_normals(exact_normals(dz_drow, dz_dcol).astype(np.float32), seamless=True)
    assert got.dtype == np.float32 and got.shape == (h, w)
    # Band-limited and periodic: exact up to float32 rounding (amplitude 5).
    np.testing.assert_allclose(got, z - z.mean(), atol=1e-4)


@pytest.mark.parametrize("h, w", [(96, 128), (75, 61)])
def test_non_periodic_field_is_recovered_mirrored(h, w):
    z, dz_drow, dz_dcol = bumps_and_tilt(h, w)
    normals = exact_normals(dz_drow, dz_dcol).astype(np.float32)
    got = height_from_normals(normals, seamless=False)
    expected = untilted(z, dz_drow, dz_dcol)  # the mean slope (the tilt) is removed by design
    span = np.ptp(expected)
    error = np.abs(got - expected)
    # Within 0.5 % of the height range everywhere, 0.1 % in RMS: the residual is the ringing of
    # the bump cut by the left border, whose slope jumps at the mirror line.
    assert error.max() < 5e-3 * span
    assert np.sqrt(np.mean(error**2)) < 1e-3 * span
    # Wrapping the same photo joins its left and right borders, which do not match: far worse,
    # which is why non-seamless photos are mirrored.
    wrapped = height_from_normals(normals, seamless=True)
    assert np.abs(wrapped - expected).max() > 10 * error.max()


def test_banded_transform_matches_the_textbook_formula():
    rng = np.random.default_rng(0)
    p, q = rng.normal(0, 1, (2, 300, 170))  # not integrable, and more than two bands both ways
    got = integrate_slopes(p.astype(np.float32), q.astype(np.float32), seamless=False)
    expected = textbook_mirrored_fc(p, q)
    np.testing.assert_allclose(got, expected, atol=1e-4 * np.ptp(expected))


def test_orientation_follows_the_opengl_convention():
    # A normal tilted to -x and -Y faces down-left: the surface rises to the right (+x) and
    # towards the top of the image (+Y up, towards row 0).
    normal = np.array([[[-0.1, -0.2, 1.0]]], np.float32)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    p, q = slopes_from_normals(normal)
    np.testing.assert_allclose(p, 0.1, rtol=1e-6)  # dz/dx = -nx / nz
    np.testing.assert_allclose(q, -0.2, rtol=1e-6)  # dz/drow = -dz/dy = +ny / nz
    # A hill in the top-right quarter comes out there, not mirrored left-right or up-down.
    h, w = 48, 64
    r, c = np.mgrid[0:h, 0:w].astype(np.float64)
    hill = np.exp(-((r - 12) ** 2 + (c - 48) ** 2) / (2 * 5.0**2))
    normals = exact_normals(-hill * (r - 12) / 25.0, -hill * (c - 48) / 25.0).astype(np.float32)
    for seamless in (False, True):
        z = height_from_normals(normals, seamless=seamless)
        assert np.unravel_index(np.argmax(z), z.shape) == (12, 48)


def test_grazing_normals_give_bounded_slopes():
    normal = np.array([[[1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]], np.float32)
    p, q = slopes_from_normals(normal)
    assert p[0, 0] == pytest.approx(-1 / MIN_NZ) and q[0, 1] == pytest.approx(-1 / MIN_NZ)


@settings(max_examples=50, deadline=None)
@given(st.integers(4, 40), st.integers(4, 40), st.floats(0.0, 50.0), st.integers(0, 2**16))
def test_normalise_height_inverts(h, w, amplitude, seed):
    z = (amplitude * np.random.default_rng(seed).normal(size=(h, w))).astype(np.float32)
    value, scale, offset = normalise_height(z)
    assert value.dtype == np.float32 and value.min() >= 0 and value.max() <= 1
    np.testing.assert_allclose(value * scale + offset, z, atol=1e-5 * max(scale, 1.0))
    if scale > 0:
        assert value.min() == 0 and value.max() == pytest.approx(1)


def test_flat_height_is_mid_grey_with_scale_zero():
    value, scale, offset = normalise_height(np.zeros((8, 8), np.float32))
    assert scale == 0 and offset == 0 and np.all(value == 0.5)


@pytest.mark.parametrize("fmt, dtype, quantum", [("png", np.uint16, 1 / 65535), ("tiff", np.uint16, 1 / 65535),
                                                  ("exr", np.float32, 1e-7), ("exr32", np.float32, 1e-7)])
def test_height_file_round_trip_with_its_scale(tmp_path, fmt, dtype, quantum):
    import OpenImageIO as oiio

    _, dz_drow, dz_dcol = bumps_and_tilt(40, 56)
    z = height_from_normals(exact_normals(dz_drow, dz_dcol), seamless=False)
    value, scale, offset = normalise_height(z)
    path = tmp_path / f"h.{sio.get_format(fmt).extension}"
    sio.write_map(path, "height", value, fmt=fmt, metadata={HEIGHT_SCALE_KEY: scale, HEIGHT_OFFSET_KEY: offset})
    spec = oiio.ImageInput.open(str(path)).spec()
    assert spec.nchannels == 1
    assert spec.format == oiio.TypeDesc(oiio.UINT16 if dtype == np.uint16 else oiio.FLOAT)
    meta = sio.read_metadata(path)
    assert float(meta[HEIGHT_SCALE_KEY]) == scale and float(meta[HEIGHT_OFFSET_KEY]) == offset  # repr: exact
    back = sio.read_map(path, "height")
    np.testing.assert_allclose(back[..., 0], value, atol=quantum / 2 + 1e-7)
    recovered = back[..., 0] * float(meta[HEIGHT_SCALE_KEY]) + float(meta[HEIGHT_OFFSET_KEY])
    np.testing.assert_allclose(recovered, z, atol=scale * (quantum / 2 + 1e-6))


def test_2048_square_map_in_bounded_memory():
    rng = np.random.default_rng(1)
    normal = rng.normal(0, 0.2, (2048, 2048, 3)).astype(np.float32)
    normal[..., 2] = 1
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    tracemalloc.start()
    try:
        z = height_from_normals(normal, seamless=False)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert z.shape == (2048, 2048) and z.dtype == np.float32 and np.all(np.isfinite(z))
    # numpy's allocations only: about 33 bytes per pixel, where one unbanded 2H x 2W transform
    # takes over 130.
    assert peak < 40 * 2048 * 2048
