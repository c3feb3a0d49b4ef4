"""Tile placement: training crops rendered as tiles of larger phone photos (scenes.TilePlacement).

References are independent of the fast path: a render of the whole photo (float64) cropped to the
tile, the stated distributions (binomial and Kolmogorov-Smirnov bounds), the phone geometry written
out by hand, and draws recorded before placement existed.
"""

from __future__ import annotations

import math

import pytest
import torch

from surfacenet_cli.errors import InputError
from surfacenet_cli.rendering import render as R
from surfacenet_cli.training import datasets
from surfacenet_cli.training.stream import _render_inputs


def random_svbrdf(b: int, size: int, *, seed: int, rough: tuple[float, float] = (0.1, 0.95), tilt: float = 0.4,
                  dtype=torch.float32) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    n = torch.randn(b, 3, size, size, generator=g) * tilt
    n[:, 2] = n[:, 2].abs() + 0.5
    n = n / n.norm(dim=1, keepdim=True)
    lo, hi = rough
    return torch.cat([
        0.05 + 0.9 * torch.rand(b, 3, size, size, generator=g),
        n,
        lo + (hi - lo) * torch.rand(b, 1, size, size, generator=g),
        0.02 + 0.9 * torch.rand(b, 3, size, size, generator=g),
    ], 1).to(dtype)


def ks_uniform(samples: torch.Tensor) -> float:
    """Kolmogorov-Smirnov distance of samples in [0, 1] from the uniform distribution."""
    x, _ = torch.sort(samples.double().flatten())
    n = x.numel()
    i = torch.arange(1, n + 1, dtype=torch.float64)
    return float(torch.maximum(i / n - x, x - (i - 1) / n).max())


# ------------------------------------------------------------------------ no placement: unchanged


def test_without_placement_the_scenes_and_photos_are_those_drawn_before_placement_existed():
    # Recorded at commit 4791bc1 (before TilePlacement): scenes, and the generator's next draw.
    # The draws are exact; values computed from them (exp, products) may differ in the last bit
    # between CPUs' vector code (AVX-512 vs AVX2), hence rtol 1e-6 on those.
    g = torch.Generator().manual_seed(11)
    s = R.sample_scenes(4, generator=g, natural_fraction=0.5, placement=None)
    torch.testing.assert_close(s.camera, torch.tensor([
        [0.02587508037686348, -0.02212565764784813, 2.16518235206604],
        [0.05854024365544319, 0.011688466183841228, 2.334749698638916],
        [0.13512533903121948, -0.2870500385761261, 2.490952253341675],
        [-0.03821289911866188, -0.01756523922085762, 3.145808696746826]]), rtol=0, atol=0)
    torch.testing.assert_close(s.light_pos[:, 0], torch.tensor([
        [3.4215989112854004, -0.5117101669311523, 3.899327278137207],
        [1.2061011791229248, 2.246568441390991, 2.6577494144439697],
        [0.1542956680059433, -0.2932208180427551, 1.5628198385238647],
        [0.3801572322845459, 1.307081937789917, 1.8895578384399414]]), rtol=0, atol=0)
    torch.testing.assert_close(s.light_intensity[:, 0, 0],
                               torch.tensor([12.698624610900879, 0.0, 1.2535228729248047, 3.227951765060425]),
                               rtol=1e-6, atol=0)
    assert float(torch.rand(1, generator=g)) == 0.24363231658935547

    g = torch.Generator().manual_seed(3)
    n = torch.cat([torch.rand(3, 2, 16, 16, generator=g) * 1.2 - 0.6, torch.ones(3, 1, 16, 16)], 1)
    svbrdf = torch.cat([torch.rand(3, 3, 16, 16, generator=g), n / n.norm(dim=1, keepdim=True),
                        torch.rand(3, 1, 16, 16, generator=g) * 0.8 + 0.1, torch.rand(3, 3, 16, 16, generator=g) * 0.3], 1)
    g = torch.Generator().manual_seed(5)
    photo = datasets.render_inputs(svbrdf, generator=g)
    torch.testing.assert_close(photo.sum(dim=(1, 2, 3)), torch.tensor([343.9764709472656, 259.937255859375, 295.1412048339844]),
                               rtol=1e-5, atol=0)
    assert float(torch.rand(1, generator=g)) == 0.4525589942932129


def test_the_centre_share_is_exactly_the_scenes_without_placement():
    plain = R.sample_scenes(64, generator=torch.Generator().manual_seed(2))
    centred = R.sample_tile_scenes(64, generator=torch.Generator().manual_seed(2),
                                   placement=R.TilePlacement(centre_probability=1.0))
    assert torch.equal(centred.scale, torch.ones(64)) and torch.equal(centred.offset, torch.zeros(64, 2))
    for field in ("camera", "light_pos", "light_intensity", "dir_direction", "dir_irradiance"):
        assert torch.equal(getattr(centred.tile, field), getattr(plain, field)), field


# ------------------------------------------------------------------------------ distribution


def _preset_placement() -> R.TilePlacement:
    from surfacenet_cli.training import config as tc

    return R.TilePlacement.coerce(tc.preset("compact-cpu")["data"]["scenes"]["placement"])


@pytest.mark.parametrize("placement", [R.TilePlacement(), _preset_placement()], ids=["defaults", "compact-cpu"])
def test_drawn_scales_and_positions_follow_the_stated_distribution(placement):
    n = 20000
    scale, offset = placement.sample(n, torch.Generator().manual_seed(0))
    centre = scale == 1
    p = placement.centre_probability
    assert abs(float(centre.double().mean()) - p) < 4 * math.sqrt(p * (1 - p) / n)
    lo, hi = placement.scale_range
    k = scale[~centre]
    # ln k uniform on [ln lo, ln hi]: KS distance under the 0.1 % critical value 1.95 / sqrt(m).
    assert ks_uniform((k.log() - math.log(lo)) / (math.log(hi) - math.log(lo))) < 1.95 / math.sqrt(k.numel())
    assert float(k.min()) >= lo and float(k.max()) <= hi
    # The crop lies inside the photo: |photo centre − crop centre| <= k − 1 per axis, uniformly.
    assert bool((offset.abs() <= (scale - 1)[:, None] + 1e-6).all())
    assert torch.equal(offset[centre], torch.zeros(int(centre.sum()), 2))
    u = (offset[~centre] / (k - 1)[:, None] + 1) / 2
    for axis in (0, 1):
        assert ks_uniform(u[:, axis]) < 1.95 / math.sqrt(k.numel())


def test_the_default_preset_trains_on_tiles_of_large_photos_and_on_centred_crops():
    # Issue 12: capture's tiles of a 2048² photo in 192-px tiles are k ≈ 10.7; a quarter of the
    # preset's flash photos are such tiles, the rest the paper's centred setting.
    placement = _preset_placement()
    assert placement.centre_probability == 0.75
    assert placement.scale_range[0] == 1.0 and placement.scale_range[1] >= 2048 / 192
    scale, _ = placement.sample(4000, torch.Generator().manual_seed(3))
    assert float((scale > 8).double().mean()) > 0.02  # far tiles, most never see the highlight


def test_tile_scenes_put_the_phone_above_the_photo_centre():
    b = 4000
    placement = R.TilePlacement(scale_range=(2.0, 8.0), fov_range_deg=(60.0, 70.0))
    spread = R.DEFAULT_FLASH_SPREAD
    s = R.sample_tile_scenes(b, generator=torch.Generator().manual_seed(1), placement=placement)
    tiled = s.scale > 1
    assert 0 < int(tiled.sum()) < b
    k = s.scale[:, None]
    # Photo units: the camera above the photo's centre (jittered only for k = 1) at the height that
    # sees the photo, whose fov lies in the phone's range for k > 1 and the spread's for k = 1.
    fov = torch.rad2deg(2 * torch.atan(1 / s.photo.camera[:, 2]))
    assert float(fov[tiled].min()) >= 60 - 1e-3 and float(fov[tiled].max()) <= 70 + 1e-3
    assert float(fov[~tiled].min()) >= spread.fov_range_deg[0] - 1e-3
    assert float(fov[~tiled].max()) <= spread.fov_range_deg[1] + 1e-3
    assert torch.equal(s.photo.camera[tiled, :2], torch.zeros(int(tiled.sum()), 2))
    assert float(s.photo.camera[~tiled, :2].std()) > 0.2
    # Crop units: camera at (photo centre − crop centre, k · distance), flash k times further.
    torch.testing.assert_close(s.tile.camera[:, :2], s.offset + s.photo.camera[:, :2])
    torch.testing.assert_close(s.tile.camera[:, 2], s.scale * s.photo.camera[:, 2])
    torch.testing.assert_close(s.tile.light_pos - s.tile.camera[:, None], (s.photo.light_pos - s.photo.camera[:, None]) * k[:, :, None])
    # The irradiance below each flash point (I / h²) is the photo's, i.e. the spread's.
    e_tile = s.tile.light_intensity / s.tile.light_pos[..., 2:3] ** 2
    e_photo = s.photo.light_intensity / s.photo.light_pos[..., 2:3] ** 2
    torch.testing.assert_close(e_tile, e_photo, rtol=1e-5, atol=0)
    torch.testing.assert_close(s.tile.dir_irradiance, s.photo.dir_irradiance)
    # A tiled photo's flash is at the camera's height (beside the lens); k = 1 keeps the fitted
    # spread of heights (mean 0.54).
    ratio = s.photo.light_pos[:, 0, 2] / s.photo.camera[:, 2]
    torch.testing.assert_close(ratio[tiled], torch.ones(int(tiled.sum())))
    assert abs(float(ratio[~tiled].mean()) - spread.height_ratio_mean) < 0.02
    fitted = R.sample_tile_scenes(b, generator=torch.Generator().manual_seed(1),
                                  placement=R.TilePlacement(scale_range=(2.0, 8.0), height_ratio=None))
    assert abs(float((fitted.photo.light_pos[:, 0, 2] / fitted.photo.camera[:, 2]).mean())
               - spread.height_ratio_mean) < 0.02


def test_natural_scenes_are_not_placed():
    s = R.sample_tile_scenes(6, generator=torch.Generator().manual_seed(4), natural_fraction=1.0,
                             placement=R.TilePlacement(centre_probability=0.0))
    assert torch.equal(s.scale, torch.ones(6))
    assert torch.equal(s.tile.camera, s.photo.camera) and torch.equal(s.tile.light_pos, s.photo.light_pos)
    mixed = R.sample_tile_scenes(400, generator=torch.Generator().manual_seed(4), natural_fraction=0.5,
                                 placement=R.TilePlacement(centre_probability=0.0))
    natural = mixed.photo.dir_irradiance[:, 2:].abs().sum((1, 2)) > 0  # a sky: many directional lights
    assert 100 < int(natural.sum()) < 300
    assert torch.equal(mixed.scale[natural], torch.ones(int(natural.sum())))
    assert bool((mixed.scale[~natural] > 1).all())


# ------------------------------------------------------------------ fast path = crop of the photo


@pytest.mark.parametrize(("crop", "window", "top", "left"), [
    (16, 48, 0, 32),    # k = 3, top-right corner tile
    (16, 40, 13, 5),    # k = 2.5, off the grid of tiles
    (12, 84, 36, 36),   # k = 7, the centre tile
    (12, 12, 0, 0),     # k = 1, the crop is the photo
])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rendering_the_tile_equals_cropping_a_render_of_the_whole_photo(crop, window, top, left, seed):
    # Photo scenes of the spread (point and disc flashes, ambient light) in photo units; the
    # whole photo's maps are random, the tile's are their crop.
    photo = R.sample_scenes(3, generator=torch.Generator().manual_seed(seed))
    maps = random_svbrdf(3, window, seed=seed, dtype=torch.float64)
    reference = R.render(maps, photo)[..., top:top + crop, left:left + crop]
    k = window / crop
    # The crop's centre in photo units (x right, y up, row 0 at the top), times k: crop units.
    centre = torch.tensor([(left + crop / 2 - window / 2) * 2 / window, -(top + crop / 2 - window / 2) * 2 / window],
                          dtype=torch.float64)
    tile = R.place_scene(photo.to(dtype=torch.float64), k, -centre * k)
    fast = R.render(maps[..., top:top + crop, left:left + crop], tile)
    torch.testing.assert_close(fast, reference, rtol=1e-10, atol=1e-12)
    fast32 = R.render(maps[..., top:top + crop, left:left + crop].float(), R.place_scene(photo, k, (-centre * k).float()))
    # float32 near a sharp GGX peak (radiance ~70): relative error up to ~5e-4.
    torch.testing.assert_close(fast32, reference.float(), rtol=1e-3, atol=1e-5)


# --------------------------------------------------------------------- exposure of the whole photo


def photo_of_tiles(offsets: list[tuple[float, float]], scale: float) -> R.TileScenes:
    """One photo (a flash over its centre), as seen by tiles at ``offsets``."""
    photo = R.flash_scene(1, fov_deg=40.0, light_offset=(0.0, 0.0, -1.2),
                          intensity=math.exp(R.DEFAULT_FLASH_SPREAD.log_irradiance_mean) * 1.55**2)
    n = len(offsets)
    photo = photo.repeat(n)
    off = torch.tensor(offsets)
    return R.TileScenes(tile=R.place_scene(photo, scale, off), photo=photo, scale=torch.full((n,), scale), offset=off)


def test_every_tile_of_a_photo_gets_the_whole_photo_gain():
    # Shiny and flat: the flash's highlight, at the photo's centre, clips.
    maps = random_svbrdf(1, 64, seed=7, rough=(0.15, 0.3), tilt=0.0).repeat(3, 1, 1, 1)
    scenes = photo_of_tiles([(0.0, 0.0), (7.0, -7.0), (-7.5, 3.0)], 8.5)
    radiance = R.render(maps, scenes.tile)
    # Exposed so that only the specular highlight under the flash would clip.
    params = R.PhotoParams(exposure=torch.full((3,), 0.3), white_balance=torch.ones(3, 3), noise_std=torch.zeros(3),
                           jpeg_quality=torch.zeros(3, dtype=torch.long), clip_budget=torch.full((3,), 1e-3))
    gain = datasets.metered_highlight_gain(maps, scenes, radiance, params)
    assert float(gain[0]) < 0.9  # the photo's highlight is protected...
    torch.testing.assert_close(gain, gain[:1].expand(3), rtol=0, atol=0)  # ...by the same gain in every tile
    # Metered on the far tiles themselves, they would not be darkened at all.
    own = R.highlight_gain(radiance[1:], 1e-3, exposure=0.3)
    assert torch.equal(own, torch.ones(2))


def test_the_metered_gain_is_close_to_metering_a_full_render_of_the_photo():
    # The reference: the photo is the crop's material throughout (its maps tiled k × k), rendered
    # at full resolution and metered. Flat and bumpy shiny materials, log-uniform exposures and
    # clip budgets; compared where either gain lies strictly between no darkening and the floor.
    crop, k, b = 96, 3, 24
    maps = torch.cat([random_svbrdf(b // 2, crop, seed=3, rough=(0.1, 0.6), tilt=0.0),
                      random_svbrdf(b // 2, crop, seed=4, rough=(0.1, 0.6), tilt=0.3)])
    scenes = photo_of_tiles([(0.0, 0.0)] * b, float(k))
    g = torch.Generator().manual_seed(0)
    params = R.PhotoParams(exposure=torch.exp(math.log(0.05) + math.log(6.0) * torch.rand(b, generator=g)),
                           white_balance=torch.ones(b, 3), noise_std=torch.zeros(b),
                           jpeg_quality=torch.zeros(b, dtype=torch.long),
                           clip_budget=torch.exp(math.log(1e-3) + math.log(30.0) * torch.rand(b, generator=g)))
    radiance = R.render(maps, scenes.tile)
    reference = R.highlight_gain(R.render(maps.repeat(1, 1, k, k), scenes.photo), params.clip_budget,
                                 exposure=params.exposure)
    floor = 1 / R.MAX_HIGHLIGHT_DARKENING + 1e-4

    def error(gain: torch.Tensor) -> torch.Tensor:
        inside = ((reference > floor) & (reference < 1)) | ((gain > floor) & (gain < 1))
        assert int(inside.sum()) >= 5
        return (gain.log() - reference.log())[inside].abs()

    metered = error(datasets.metered_highlight_gain(maps, scenes, radiance, params))
    assert float(metered.mean()) < 0.2
    # Metering the centre tile alone (to_photo's own highlight protection) is much further off.
    own = error(R.highlight_gain(radiance, params.clip_budget, exposure=params.exposure))
    assert float(own.mean()) > 2 * float(metered.mean())


def test_metering_samples_are_a_fixed_shuffled_subset_of_the_pixels():
    maps = random_svbrdf(2, 20, seed=1)
    sub = datasets.metering_samples(maps, 2)
    assert sub.shape == (2, 10, 10, 10)
    torch.testing.assert_close(datasets.metering_samples(maps, 2), sub, rtol=0, atol=0)
    flat, picked = maps.flatten(2), sub.flatten(2)
    # Every sample is one pixel (all 10 channels together), no pixel twice, the same ones per item.
    match = (picked[0][:, :, None] == flat[0][:, None, :]).all(0)
    assert bool((match.sum(1) == 1).all()) and int(match.any(0).sum()) == 100
    index = match.float().argmax(1)
    torch.testing.assert_close(picked[1], flat[1][:, index], rtol=0, atol=0)
    assert not bool((index.diff() > 0).all())  # shuffled, not in scan order


# ------------------------------------------------------------------------------ options


def test_placement_options_from_a_config_dict():
    assert R.TilePlacement.coerce(None) is None
    p = R.TilePlacement.coerce({"scale_range": [2, 4], "fov_range_deg": None})
    assert p == R.TilePlacement(scale_range=(2.0, 4.0), fov_range_deg=None)
    assert R.TilePlacement.coerce(p) is p
    assert R.TilePlacement.coerce({}) == R.TilePlacement()
    with pytest.raises(InputError, match="unknown placement key.*'k'.*valid keys: centre_probability, scale_range, fov_range_deg"):
        R.TilePlacement.coerce({"k": 3})
    with pytest.raises(InputError, match="scale_range"):
        R.TilePlacement.coerce({"scale_range": [0.5, 3]})
    with pytest.raises(InputError, match="centre_probability"):
        R.TilePlacement(centre_probability=1.5)
    with pytest.raises(InputError, match="must be a TilePlacement"):
        R.TilePlacement.coerce(3)


def test_the_trainer_passes_placement_from_data_scenes():
    maps = random_svbrdf(6, 32, seed=5)
    options = {"natural_fraction": 0.3, "placement": {"centre_probability": 0.0, "scale_range": [4, 8]}}
    a = _render_inputs(maps, torch.Generator().manual_seed(9), options)[0]
    b = _render_inputs(maps, torch.Generator().manual_seed(9), options)[0]
    plain = _render_inputs(maps, torch.Generator().manual_seed(9), {"natural_fraction": 0.3})[0]
    assert a.shape == (6, 3, 32, 32) and 0 <= float(a.min()) and float(a.max()) <= 1
    assert torch.equal(a, b) and not torch.equal(a, plain)
    with pytest.raises(InputError, match="valid keys"):
        _render_inputs(maps, torch.Generator().manual_seed(9), {"placement": {"k_max": 8}})


def test_one_placement_field_is_set_over_the_presets_placement():
    from surfacenet_cli.training import config as tc

    base = tc.load_config(None, preset_name="compact-cpu")
    assert base["data"]["scenes"]["placement"] == {"centre_probability": 0.75}
    config = tc.validate(tc.apply_overrides(base, ["data.scenes.placement.centre_probability=0.35",
                                                   "data.scenes.placement.scale_range=[1, 8]"]))
    assert config["data"]["scenes"]["placement"] == {"centre_probability": 0.35, "scale_range": [1, 8]}
    assert (R.TilePlacement.coerce(config["data"]["scenes"]["placement"])
            == R.TilePlacement(centre_probability=0.35, scale_range=(1.0, 8.0)))
    # The free-form dict takes any key; the placement itself names the bad one.
    typo = tc.apply_overrides(base, ["data.scenes.placement.centre=1.0"])
    with pytest.raises(InputError, match="unknown placement key.*'centre'"):
        R.TilePlacement.coerce(typo["data"]["scenes"]["placement"])


def test_highlight_gain_is_to_photos_and_its_sample_rank_is_interpolated():
    radiance = R.render(random_svbrdf(3, 24, seed=2), R.flash_scene(3))
    budget = torch.tensor([1e-3, 2e-2, 0.1])
    gain = R.highlight_gain(radiance, budget, exposure=1.5)
    assert float(gain.min()) < 1
    photo = R.to_photo(radiance, exposure=1.5, clip_budget=budget, quantize=False)
    torch.testing.assert_close(R.to_photo(radiance, exposure=1.5 * gain, quantize=False), photo)
    # 100 pixels of brightness 1.01, 1.02, ..., 2.00 (the 5th brightest is 1.96).
    ramp = (1 + torch.arange(1, 101, dtype=torch.float32) / 100).reshape(1, 1, 10, 10).expand(1, 3, 10, 10)
    # An n-pixel photo's own: 5 % of 100 may clip, so the 6th brightest (1.95) is brought to 1.
    torch.testing.assert_close(R.highlight_gain(ramp, 0.05), torch.tensor([1 / 1.95]))
    # A sample: rank 0.05 · 101 = 5.05 from the top, between 1.96 and 1.95.
    torch.testing.assert_close(R.highlight_gain(ramp, 0.05, sample=True), torch.tensor([1 / (1.96 - 0.05 * 0.01)]))
    # Fewer than one sample allowed above the level: the brightest.
    torch.testing.assert_close(R.highlight_gain(ramp, 1e-3, sample=True), torch.tensor([1 / 2.0]))


# ------------------------------------------------------------------ whole phone photos (eval)


def _corner_to_peak(photo: torch.Tensor, patch: int) -> float:
    """Mean linear brightness of the 4 corner patches over that of the brightest patch."""
    from surfacenet_cli.rendering.photo import srgb_to_linear

    lin = srgb_to_linear(photo).mean(1, keepdim=True)
    blocks = torch.nn.functional.avg_pool2d(lin, patch)[0, 0]
    corners = (blocks[0, 0] + blocks[0, -1] + blocks[-1, 0] + blocks[-1, -1]) / 4
    return float(corners / blocks.max())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_phone_photo_of_a_flat_matte_surface_falls_off_as_a_point_flash_beside_the_lens(seed):
    # Flat, matte (specular 0), dark enough not to clip; no ambient light, noise or JPEG. A point
    # flash at the camera's height h above the centre lights a point d away with h / (h² + d²)^1.5
    # of the centre's irradiance: at the corners d / h = sqrt(2) tan(fov / 2), and the phone's
    # field of view across the photo is 55-72 deg, so the ratio lies in [0.339, 0.522] (float64
    # below). The flash's lateral offset from the lens (std 0.05 photo units) moves the corners'
    # mean only to second order: 0.02 of slack.
    size = 128
    svbrdf = torch.zeros(1, 10, size, size)
    svbrdf[:, 0:3] = 0.05
    svbrdf[:, 5] = 1.0
    svbrdf[:, 6] = 1.0
    spread = R.FlashSpread(ambient_probability=0.0, disc_probability=0.0)
    photo = datasets.render_phone_photos(svbrdf, generator=torch.Generator().manual_seed(seed), spread=spread,
                                         noise_std_range=(1e-6, 1e-6), jpeg_probability=0.0, clip_budget_range=None)
    assert photo.shape == (1, 3, size, size) and float(photo.max()) < 1.0

    def ratio(fov_deg: float) -> float:
        t2 = 2 * math.tan(math.radians(fov_deg) / 2) ** 2
        return (1 + t2) ** -1.5

    lo, hi = ratio(72.0), ratio(55.0)
    assert (round(lo, 3), round(hi, 3)) == (0.339, 0.522)
    got = _corner_to_peak(photo, 8)
    assert lo - 0.02 <= got <= hi + 0.02, got


def test_phone_photos_are_deterministic_per_seed_and_differ_between_seeds():
    svbrdf = torch.rand(1, 10, 32, 32, generator=torch.Generator().manual_seed(5))
    a, b, c = (datasets.render_phone_photos(svbrdf, generator=torch.Generator().manual_seed(s)) for s in (3, 3, 4))
    assert torch.equal(a, b) and not torch.equal(a, c)
    with pytest.raises(ValueError, match="svbrdf must be"):
        datasets.render_phone_photos(svbrdf[:, :9])
