"""The coarse-to-fine fit on photo sets rendered from known maps."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from fitting_helpers import bumpy_material  # noqa: E402

from surfacenet_cli.conventions import CHANNEL_SLICES  # noqa: E402
from surfacenet_cli.fitting import fit as FT  # noqa: E402
from surfacenet_cli.fitting.observations import downsample_observations  # noqa: E402
from surfacenet_cli.fitting.settings import settings_for  # noqa: E402
from surfacenet_cli.rendering.photo import linear_to_srgb  # noqa: E402
from surfacenet_cli.training import metrics as M  # noqa: E402


def _trivial(maps_like: torch.Tensor, photo_srgb: torch.Tensor) -> torch.Tensor:
    return M.trivial_baseline(photo_srgb[None])


def _relit(maps, held, gain):
    pred = FT.render_photos(maps, held, torch.full((held.count,), gain))
    return float(torch.sqrt(((linear_to_srgb(pred) - linear_to_srgb(held.photos)) ** 2).mean()))


def test_level_sizes_halve_down_to_the_coarsest():
    assert FT.level_sizes((256, 256), 64) == [(64, 64), (128, 128), (256, 256)]
    assert FT.level_sizes((100, 60), 32) == [(50, 30), (100, 60)]
    assert FT.level_sizes((40, 40), 64) == [(40, 40)]


def test_a_coarse_pixel_next_to_a_clipped_one_is_left_out():
    truth = bumpy_material(16)
    from surfacenet_cli.fitting import synthetic as S

    poses = S.draw_poses(2, generator=torch.Generator().manual_seed(0))
    photos, _ = S.shoot_rectified(truth, poses, generator=torch.Generator().manual_seed(0))
    obs = S.observations_from_photos(photos, poses)
    obs.valid[0, 0, 3, 3] = 0
    small = downsample_observations(obs, (8, 8))
    assert float(small.valid[0, 0, 1, 1]) == 0.0 and float(small.valid[1, 0, 1, 1]) == 1.0
    assert float(small.valid[0].sum()) == 63


def test_a_fit_started_at_the_truth_stays_there(photo_set):
    truth = bumpy_material(32)
    obs, _, _, _ = photo_set(truth, given=5)
    settings = settings_for(5).with_(iterations=60, coarsest=16)
    result = FT.fit_maps(obs, truth, settings)
    rmse = {k: float(v) for k, v in M.map_rmse(result.maps, truth).items()}
    # sensor noise (0.004) and 8-bit codes move the optimum a little from the truth
    assert rmse["diffuse"] < 0.01 and rmse["normal"] < 0.01 and rmse["roughness"] < 0.03 and rmse["specular"] < 0.01
    assert max(result.rmse_fit) < 0.01
    assert not any(result.excluded)


def test_a_set_is_fitted_back_from_the_trivial_maps(photo_set):
    truth = bumpy_material(48, seed=1)
    obs, held, photos, _ = photo_set(truth, given=5, held=3, seed=1)
    start = _trivial(truth, photos[0])
    result = FT.fit_maps(obs, start, settings_for(5).with_(coarsest=24))
    fitted = {k: float(v) for k, v in M.map_rmse(result.maps, truth).items()}
    trivial = {k: float(v) for k, v in M.map_rmse(start, truth).items()}
    flat = trivial["normal"]
    assert fitted["normal"] < 0.6 * flat
    assert fitted["diffuse"] < 0.5 * trivial["diffuse"]
    gain = result.light_power * float(torch.tensor(result.exposures).log().mean().exp())
    start_gain = float(FT.fit_gains(start, obs).log().mean().exp())
    assert _relit(result.maps, held, gain) < 0.6 * _relit(start, held, start_gain)
    assert max(result.rmse_fit) < 0.5 * min(result.rmse_start)


def test_the_same_inputs_give_the_same_maps(photo_set):
    truth = bumpy_material(24, seed=2)
    obs, _, photos, _ = photo_set(truth, given=3, seed=2)
    start = _trivial(truth, photos[0])
    settings = settings_for(3).with_(iterations=30, coarsest=12)
    a = FT.fit_maps(obs, start, settings)
    b = FT.fit_maps(obs, start, settings)
    assert torch.equal(a.maps, b.maps)
    assert a.exposures == b.exposures


def test_chunked_rendering_gives_the_same_fit(photo_set):
    truth = bumpy_material(24, seed=3)
    obs, _, photos, _ = photo_set(truth, given=3, seed=3)
    start = _trivial(truth, photos[0])
    # A few steps: the same sums in another order differ by float32 rounding, which many Adam steps amplify.
    settings = settings_for(3).with_(iterations=3, min_iterations=3, coarsest=12, global_search=False)
    whole = FT.fit_maps(obs, start, settings)
    banded = FT.fit_maps(obs, start, settings.with_(chunk_pixels=3 * 24 * 5))  # bands of 5 rows
    assert torch.allclose(whole.maps, banded.maps, atol=1e-4)
    assert whole.rmse_fit == pytest.approx(banded.rmse_fit, abs=1e-5)


def test_a_photo_far_off_the_others_is_left_out(photo_set):
    truth = bumpy_material(32, seed=4)
    obs, _, photos, _ = photo_set(truth, given=5, seed=4)
    # photo 2 shows another material (a moved camera, a wrong pose): its residual stands out
    other = bumpy_material(32, seed=9)
    other[:, CHANNEL_SLICES["diffuse"]] = other[:, CHANNEL_SLICES["diffuse"]].flip(-1)
    from surfacenet_cli.fitting import synthetic as S

    poses = S.Poses(obs.cameras[2:3], obs.lights[2:3])
    wrong, _ = S.shoot_rectified(other, poses, generator=torch.Generator().manual_seed(0))
    obs.photos[2] = S.observations_from_photos(wrong, poses).photos[0]
    result = FT.fit_maps(obs, _trivial(truth, photos[0]), settings_for(5).with_(iterations=60, coarsest=16))
    assert result.excluded == [False, False, True, False, False]
    kept = [r for r, e in zip(result.rmse_fit, result.excluded, strict=True) if not e]
    assert result.rmse_fit[2] > 2 * max(kept)


def test_bad_start_shape_is_refused(photo_set):
    truth = bumpy_material(16)
    obs, _, _, _ = photo_set(truth, given=2)
    with pytest.raises(ValueError, match="start"):
        FT.fit_maps(obs, truth[:, :, :8], settings_for(2))
