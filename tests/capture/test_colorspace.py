"""Colour handling: the sRGB transfer function and source colour spaces, against colour-science."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from image_files import ADOBE_RGB_COLORANTS, DISPLAY_P3_COLORANTS, SRGB_COLORANTS, make_icc_profile

from surfacenet_cli import colorspace
from surfacenet_cli.colorspace import (
    SOURCE_COLOURSPACES,
    codes_to_linear_srgb,
    colourspace_from_icc,
    colourspace_from_name,
    get_colourspace,
    linear_to_srgb,
    srgb_to_linear,
    to_linear_srgb,
)

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    colour = pytest.importorskip("colour")

# Dense over [0, 1], both knees, and beyond the range on both sides.
SAMPLES = np.concatenate([np.linspace(-0.2, 1.5, 4001), [0.0, 0.04045, 0.0031308, 1.0]])


def test_srgb_decoding_matches_colour_science():
    inside = SAMPLES[(SAMPLES >= 0) & (SAMPLES <= 1)]
    expected = colour.models.eotf_sRGB(inside.astype(np.float64))
    # The standard's two knees (0.04045 and 12.92 * 0.0031308 = 0.0404499) disagree by 6e-8;
    # colour-science puts the decoding knee at the second, IEC 61966-2-1 at the first, so at
    # exactly 0.04045 the results differ by 2e-9.
    np.testing.assert_allclose(srgb_to_linear(inside), expected, rtol=0, atol=1e-8)
    away = np.abs(inside - 0.04045) > 1e-6
    np.testing.assert_allclose(srgb_to_linear(inside[away]), expected[away], rtol=0, atol=1e-14)


def test_srgb_encoding_matches_colour_science():
    inside = SAMPLES[(SAMPLES >= 0) & (SAMPLES <= 1)]
    expected = colour.cctf_encoding(inside.astype(np.float64), function="sRGB")
    np.testing.assert_allclose(linear_to_srgb(inside), expected, rtol=0, atol=1e-12)


def test_srgb_hand_checked_values():
    # ((0.5 + 0.055) / 1.055) ** 2.4, and the published mid-grey pair 0.18 <-> 0.4614.
    assert srgb_to_linear(0.5) == pytest.approx(0.21404114048223255, abs=1e-15)
    assert linear_to_srgb(0.18) == pytest.approx(0.46135612950044164, abs=1e-12)
    assert srgb_to_linear(0.0) == 0.0 and srgb_to_linear(1.0) == pytest.approx(1.0, abs=1e-15)
    assert srgb_to_linear(0.04045) == pytest.approx(0.04045 / 12.92, abs=1e-15)
    assert linear_to_srgb(0.0031308) == pytest.approx(0.0031308 * 12.92, abs=1e-15)


def test_srgb_round_trip_and_monotonic_everywhere():
    # Within the 6e-8 by which the standard's two knees disagree.
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(SAMPLES)), SAMPLES, atol=1e-7)
    np.testing.assert_allclose(srgb_to_linear(linear_to_srgb(SAMPLES)), SAMPLES, atol=1e-7)
    xs = np.sort(SAMPLES)
    assert np.all(np.diff(srgb_to_linear(xs)) >= 0)
    assert np.all(np.diff(linear_to_srgb(xs)) >= 0)
    # The two pieces meet: no jump at the knee.
    knee = np.array([0.04045 - 1e-9, 0.04045 + 1e-9])
    assert abs(np.diff(srgb_to_linear(knee))[0]) < 1e-8


def test_srgb_dtypes():
    assert srgb_to_linear(np.zeros(3, np.float32)).dtype == np.float32
    assert linear_to_srgb(np.zeros((2, 2), np.float64)).dtype == np.float64
    assert srgb_to_linear(np.array([0, 1])).dtype == np.float64
    assert np.ndim(srgb_to_linear(0.3)) == 0


def test_display_p3_red_is_outside_srgb():
    got = to_linear_srgb(np.array([[1.0, 0.0, 0.0]]), "Display P3")[0]
    expected = colour.RGB_to_RGB([1.0, 0.0, 0.0], "Display P3", "sRGB", apply_cctf_decoding=True,
                                 chromatic_adaptation_transform="Bradford")
    np.testing.assert_allclose(got, expected, atol=1e-6)
    # The well-known values: P3 red is about (1.2249, -0.0420, -0.0196) in linear sRGB.
    np.testing.assert_allclose(got, [1.2249, -0.0419, -0.0196], atol=5e-4)


@pytest.mark.parametrize("name", ["Display P3", "Adobe RGB (1998)", "ProPhoto RGB", "ITU-R BT.2020"])
def test_wide_gamut_conversion_matches_colour_science(name):
    rgb = np.random.default_rng(3).random((5, 7, 3)).astype(np.float32)
    expected = colour.RGB_to_RGB(rgb.astype(np.float64), SOURCE_COLOURSPACES[name].colour_name, "sRGB",
                                 apply_cctf_decoding=True, chromatic_adaptation_transform="Bradford")
    got = to_linear_srgb(rgb, name)
    assert got.dtype == np.float32 and got.shape == rgb.shape
    np.testing.assert_allclose(got, expected, atol=2e-6)


def test_adobe_rgb_grey_stays_grey_and_white_stays_white():
    # Same D65 white: neutral colours map to neutral linear values, gamma 563/256 (to the 1e-4
    # by which the two standards' published matrices and white points disagree).
    grey = to_linear_srgb(np.array([[0.5, 0.5, 0.5], [1.0, 1.0, 1.0]]), "Adobe RGB (1998)")
    np.testing.assert_allclose(grey[0], 0.5 ** (563 / 256), rtol=3e-4)
    np.testing.assert_allclose(grey[1], 1.0, rtol=3e-4)


def test_srgb_sources_need_no_matrix():
    x = np.random.default_rng(0).random((4, 4, 3)).astype(np.float32)
    np.testing.assert_allclose(to_linear_srgb(x, "sRGB"), srgb_to_linear(x), atol=1e-7)
    np.testing.assert_array_equal(to_linear_srgb(x, "linear sRGB"), x)
    np.testing.assert_allclose(to_linear_srgb(x, "gamma 2.2 Rec.709"), x.astype(np.float64) ** 2.2, rtol=1e-5)


def test_conversion_in_chunks_equals_one_block(monkeypatch):
    rgb = np.random.default_rng(1).random((9, 11, 3)).astype(np.float32)
    whole = to_linear_srgb(rgb, "Display P3")
    monkeypatch.setattr(colorspace, "_CHUNK_PIXELS", 7)  # blocks that do not divide the 99 pixels
    np.testing.assert_array_equal(to_linear_srgb(rgb, "Display P3"), whole)


def test_unknown_colour_space_lists_valid_names():
    with pytest.raises(ValueError) as err:
        to_linear_srgb(np.zeros((1, 3)), "Kodak Magic")
    assert "Kodak Magic" in str(err.value) and "Display P3" in str(err.value) and "sRGB" in str(err.value)
    with pytest.raises(ValueError):
        to_linear_srgb(np.zeros((2, 4)), "sRGB")


def test_aliases():
    assert get_colourspace("srgb_p3d65_scene").name == "Display P3"
    assert get_colourspace("adobe rgb").name == "Adobe RGB (1998)"
    assert colourspace_from_name("lin_rec709_scene") == "linear sRGB"
    assert colourspace_from_name("sRGB IEC61966-2.1") == "sRGB"
    assert colourspace_from_name("no such thing") is None


@pytest.mark.parametrize(
    "colorants, expected",
    [(DISPLAY_P3_COLORANTS, "Display P3"), (ADOBE_RGB_COLORANTS, "Adobe RGB (1998)"), (SRGB_COLORANTS, "sRGB")],
)
def test_icc_identified_by_colorants_whatever_its_name(colorants, expected):
    assert colourspace_from_icc(make_icc_profile("Vendor calibrated profile 7", colorants)) == expected


def test_icc_linear_tone_curve_with_srgb_primaries():
    assert colourspace_from_icc(make_icc_profile("x", SRGB_COLORANTS, gamma=None)) == "linear sRGB"
    assert colourspace_from_icc(make_icc_profile("x", SRGB_COLORANTS, gamma=1.0)) == "linear sRGB"


def test_icc_by_description_when_no_colorants():
    assert colourspace_from_icc(make_icc_profile("Display P3")) == "Display P3"
    assert colourspace_from_icc(make_icc_profile("Adobe RGB (1998)")) == "Adobe RGB (1998)"
    assert colourspace_from_icc(make_icc_profile("Something else")) is None


def test_icc_unknown_primaries_and_non_rgb_profiles_are_not_guessed():
    odd = ((0.55, 0.25, 0.0), (0.3, 0.7, 0.05), (0.1, 0.05, 0.75))
    # Colorants of no known space: the description decides (a calibrated P3 display's profile).
    assert colourspace_from_icc(make_icc_profile("Display P3", odd)) == "Display P3"
    assert colourspace_from_icc(make_icc_profile("Mystery", odd)) is None
    assert colourspace_from_icc(make_icc_profile("Display P3", colour_space=b"CMYK")) is None
    assert colourspace_from_icc(make_icc_profile("Display P3", colour_space=b"GRAY")) is None


@pytest.mark.parametrize("garbage", [b"", b"\0" * 50, b"x" * 200, make_icc_profile("Display P3")[:140]])
def test_icc_malformed_gives_none(garbage):
    assert colourspace_from_icc(garbage) in (None, "Display P3")
    if len(garbage) < 132:
        assert colourspace_from_icc(garbage) is None


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("name", ["sRGB", "linear sRGB", "Display P3", "Adobe RGB (1998)", "ProPhoto RGB"])
def test_integer_codes_decode_like_float_values(dtype, name):
    codes = np.random.default_rng(7).integers(0, np.iinfo(dtype).max + 1, (6, 9, 3)).astype(dtype)
    codes[0, 0] = [0, np.iinfo(dtype).max, 1]
    values = codes / np.iinfo(dtype).max
    cs = SOURCE_COLOURSPACES[name]
    if cs.colour_name is None:
        expected = to_linear_srgb(values, name)
    else:
        expected = colour.RGB_to_RGB(values, cs.colour_name, "sRGB", apply_cctf_decoding=True,
                                     chromatic_adaptation_transform="Bradford")
    got = codes_to_linear_srgb(codes[:, ::-1], name)[:, ::-1]  # strided input too
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, expected, atol=2e-6)
    with pytest.raises(ValueError):
        codes_to_linear_srgb(codes.astype(np.int32), name)
