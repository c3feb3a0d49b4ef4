"""The fit's unknowns (encoding, offsets per map at their own resolution) and its priors, each on its own."""

from __future__ import annotations

import math

import pytest

torch = pytest.importorskip("torch")

from surfacenet_cli.conventions import CHANNEL_SLICES  # noqa: E402
from surfacenet_cli.fitting import priors  # noqa: E402
from surfacenet_cli.fitting.parameters import (  # noqa: E402
    DIFFUSE_MIN,
    MIN_Z,
    OffsetField,
    decode,
    encode,
)


def _valid_maps(h: int = 6, w: int = 5, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(1, 10, h, w, generator=g) * 0.9 + 0.05
    n = torch.randn(1, 3, h, w, generator=g) * 0.3
    n[:, 2] = 1.0
    x[:, 3:6] = n / n.norm(dim=1, keepdim=True)
    return x


def test_decode_inverts_encode_inside_the_ranges():
    maps = _valid_maps()
    assert torch.allclose(decode(encode(maps)), maps, atol=1e-5)


def test_any_unconstrained_value_decodes_to_valid_maps():
    values = torch.randn(2, 9, 7, 7, generator=torch.Generator().manual_seed(3)) * 20
    maps = decode(values)
    n = maps[:, CHANNEL_SLICES["normal"]]
    assert torch.allclose(n.norm(dim=1), torch.ones(2, 7, 7), atol=1e-5)
    assert bool((n[:, 2] > 0).all())
    for name in ("diffuse", "roughness", "specular"):
        part = maps[:, CHANNEL_SLICES[name]]
        assert bool((part >= 0).all()) and bool((part <= 1).all())


def test_encode_clamps_out_of_range_values():
    maps = _valid_maps()
    maps[:, 0] = 0.0
    maps[:, 3:6] = torch.tensor([1.0, 0.0, 0.0])[None, :, None, None]  # lying flat: z = 0
    back = decode(encode(maps))
    assert torch.allclose(back[:, 0], torch.full_like(back[:, 0], DIFFUSE_MIN), atol=1e-6)
    # the normal is tilted back to z = MIN_Z at most: slope 1 / MIN_Z
    assert torch.allclose(back[:, 5], torch.full_like(back[:, 5], MIN_Z / math.sqrt(1 + MIN_Z**2)), atol=1e-5)


def test_a_zero_field_gives_the_start_and_caps_set_the_grids():
    start = _valid_maps(16, 12)
    field = OffsetField((16, 12), {"diffuse": 1 << 30, "normal": 8, "roughness": 4})
    assert torch.allclose(field.maps(encode(start)), start, atol=1e-5)
    assert tuple(field.offsets["diffuse"].shape) == (1, 3, 16, 12)
    assert tuple(field.offsets["normal"].shape) == (1, 1, 8, 6)  # a height field
    slopes = OffsetField((16, 12), {"normal": 8}, normal_as_height=False)
    assert tuple(slopes.offsets["normal"].shape) == (1, 2, 8, 6)
    assert tuple(field.offsets["roughness"].shape) == (1, 1, 4, 3)
    assert "specular" not in field.offsets  # not fitted: stays the start's


def test_height_slopes_of_a_plane_and_of_a_bump():
    from surfacenet_cli.fitting.parameters import height_slopes

    rows, cols = torch.meshgrid(torch.arange(6.0), torch.arange(8.0), indexing="ij")
    # z = 0.1 x - 0.2 row, in pixels: the normal's x/z = -dz/dx = -0.1; y is up: y/z = -dz/dy = dz/drow = -0.2
    plane = (0.1 * cols - 0.2 * rows)[None, None]
    s = height_slopes(plane)
    assert torch.allclose(s[0, 0], torch.full((6, 8), -0.1)) and torch.allclose(s[0, 1], torch.full((6, 8), -0.2))
    bump = torch.exp(-((rows - 2.5) ** 2 + (cols - 3.5) ** 2) / 2)[None, None]
    s = height_slopes(bump)
    # on a bump the normals lean outwards: right of the top, x > 0; below it (larger row, lower y), y < 0
    assert float(s[0, 0, 2, 6]) > 0 and float(s[0, 0, 2, 1]) < 0
    assert float(s[0, 1, 5, 3]) < 0 and float(s[0, 1, 0, 3]) > 0


def test_a_finer_height_field_keeps_the_relief():
    coarse = OffsetField((4, 4), {"normal": 1 << 30})
    with torch.no_grad():
        coarse.offsets["normal"].copy_(torch.arange(4.0).view(1, 1, 1, 4).expand(1, 1, 4, 4))  # slope 1 per pixel
    fine = OffsetField((8, 8), {"normal": 1 << 30}, previous=coarse)
    # heights are in pixels: at twice the resolution the same tilt is half a pixel per pixel, twice the height
    from surfacenet_cli.fitting.parameters import height_slopes

    assert torch.allclose(height_slopes(coarse.offsets["normal"])[0, 0, 1:-1, 1:-1], torch.full((2, 2), -1.0))
    assert torch.allclose(height_slopes(fine.offsets["normal"])[0, 0, 2:-2, 2:-2], torch.full((4, 4), -1.0), atol=1e-5)


def test_a_finer_field_starts_from_the_coarser_correction():
    coarse = OffsetField((4, 4), {"diffuse": 1 << 30})
    with torch.no_grad():
        coarse.offsets["diffuse"].fill_(0.7)
    fine = OffsetField((8, 8), {"diffuse": 1 << 30}, previous=coarse)
    assert torch.allclose(fine.offsets["diffuse"], torch.full((1, 3, 8, 8), 0.7))


def test_charbonnier_is_zero_at_zero_and_near_abs_far_from_it():
    x = torch.tensor([0.0, 1e-4, 0.5, -2.0])
    y = priors.charbonnier(x)
    assert y[0] == 0
    assert abs(float(y[1]) - 0.5e-8 / priors.CHARBONNIER_EPS) < 3e-8  # x² / 2ε to second order
    assert torch.allclose(y[2:], x[2:].abs() - priors.CHARBONNIER_EPS, atol=1e-6)


def test_photo_loss_is_zero_on_the_photo_and_ignores_invalid_pixels():
    photo = torch.rand(2, 3, 5, 5, generator=torch.Generator().manual_seed(0)) * 0.8
    srgb = priors._srgb(photo)
    valid = torch.ones(2, 1, 5, 5)
    total, count = priors.photo_loss(photo, srgb, valid)
    assert float(total) < 1e-5 and float(count) == 2 * 3 * 25
    wrong = photo.clone()
    wrong[:, :, 0, 0] = 1.0
    valid[:, :, 0, 0] = 0.0
    total, count = priors.photo_loss(wrong, srgb, valid)
    assert float(total) < 1e-5 and float(count) == 2 * 3 * 24


def test_per_photo_rmse_is_the_rmse_of_srgb_values():
    pred = torch.full((2, 3, 4, 4), 0.2)
    target = priors._srgb(pred)
    target[1] += 0.1
    rmse = priors.per_photo_rmse(pred, target, torch.ones(2, 1, 4, 4))
    assert torch.allclose(rmse, torch.tensor([0.0, 0.1]), atol=1e-6)


def test_start_prior_reads_the_metric_encoding():
    start = _valid_maps()
    moved = start.clone()
    moved[:, CHANNEL_SLICES["roughness"]] += 0.1
    assert abs(float(priors.start_prior(moved, start, "roughness")) - 0.01) < 1e-6
    assert float(priors.start_prior(moved, start, "diffuse")) == 0.0
    flipped = start.clone()
    flipped[:, 3] = -flipped[:, 3]  # the normal's x changes by 2x; the metric encoding halves it
    expected = float(((start[:, 3] - flipped[:, 3]) ** 2 / 4).mean())
    assert abs(float(priors.start_prior(flipped, start, "normal")) - expected / 3) < 1e-6


def test_smoothness_is_zero_for_a_constant_and_does_not_depend_on_the_grid():
    assert float(priors.smoothness(torch.full((1, 2, 8, 8), 3.0))) == 0.0

    def ramp(n: int) -> torch.Tensor:  # offset = x over the patch [-1, 1]
        x = (torch.arange(n) + 0.5) / n * 2 - 1
        return x.expand(n, n)[None, None].clone()

    coarse, fine = float(priors.smoothness(ramp(16))), float(priors.smoothness(ramp(64)))
    assert abs(coarse - fine) < 1e-3 * fine
    assert abs(fine - (1.0 - priors.CHARBONNIER_EPS)) < 1e-3  # |d offset / dx| = 1 in patch units


def test_exposure_prior():
    assert float(priors.exposure_prior(torch.zeros(4))) == 0.0
    assert abs(float(priors.exposure_prior(torch.tensor([0.1, -0.1]))) - 0.01) < 1e-7
