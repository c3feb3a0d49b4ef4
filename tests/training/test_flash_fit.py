"""flash_fit: the flash under which maps re-render a photo, and the photo's self-consistency."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from surfacenet_cli.conventions import CHANNEL_SLICES
from surfacenet_cli.rendering.render import render
from surfacenet_cli.rendering.scenes import flash_scene
from surfacenet_cli.training import flash_fit as ff
from surfacenet_cli.training.procedural.material import generate_material, to_svbrdf_array


def _photo(maps: np.ndarray, position: tuple[float, float, float], gain: tuple[float, float, float]) -> np.ndarray:
    """A linear photo of ``(H, W, 10)`` maps under a co-located flash, built with the scenes
    module's own flash (not flash_fit's), clipped at 1 like a camera."""
    h, w = maps.shape[:2]
    fov = float(np.degrees(2 * np.arctan(1 / position[2])))
    scene = flash_scene(1, camera_xy=position[:2], fov_deg=fov, intensity=1.0)
    radiance = render(torch.from_numpy(np.ascontiguousarray(maps.transpose(2, 0, 1)))[None].double(),
                      scene.to(dtype=torch.float64))[0].numpy().transpose(1, 2, 0)
    return np.clip(radiance * np.asarray(gain), 0.0, 1.0).astype(np.float32)


@pytest.mark.parametrize(("seed", "position"), [(2, (-0.5, 0.4, 1.7)), (5, (0.0, 0.0, 2.4)), (7, (1.1, -0.3, 2.1))])
def test_fit_recovers_the_flash_of_the_true_maps(one_thread, seed, position):
    maps = to_svbrdf_array(generate_material(seed, 96)).transpose(1, 2, 0)
    gain = (3.0, 2.5, 2.0)
    photo = _photo(maps, position, gain)
    fit = ff.fit_flash(photo, maps, longest=96)
    np.testing.assert_allclose(fit.position, position, atol=0.03)
    assert fit.rmse < 0.005
    assert fit.size == (96, 96)
    # Without clipping the gains are the photo's exactly; with a few clipped pixels still close.
    np.testing.assert_allclose(fit.gain, gain, rtol=0.05)
    # The trivial maps cannot explain the relief and the highlight: worse than the true maps.
    assert ff.fit_flash(photo, ff.trivial_maps(photo), longest=96).rmse > 3 * fit.rmse


def test_fit_on_a_wide_photo_uses_image_units_of_its_long_side(one_thread):
    maps = to_svbrdf_array(generate_material(11, 96)).transpose(1, 2, 0)[:48]   # 48 x 96
    position = (0.6, 0.2, 1.9)
    fit = ff.fit_flash(_photo(maps, position, (2.0, 2.0, 2.0)), maps, longest=96)
    np.testing.assert_allclose(fit.position, position, atol=0.03)
    assert fit.size == (48, 96)


def test_downsampled_maps_keep_flat_regions_and_roughen_where_normals_average_away():
    maps = np.zeros((8, 8, 10), np.float32)
    maps[..., CHANNEL_SLICES["roughness"]] = 0.3
    maps[..., CHANNEL_SLICES["normal"]] = (0.0, 0.0, 1.0)
    # The right half alternates between normals tilted by +-40 degrees about y.
    t = np.radians(40)
    maps[:, 4::2, CHANNEL_SLICES["normal"]] = (np.sin(t), 0.0, np.cos(t))
    maps[:, 5::2, CHANNEL_SLICES["normal"]] = (-np.sin(t), 0.0, np.cos(t))
    small = ff.downsample_maps(maps, 4)
    assert small.shape == (4, 4, 10)
    np.testing.assert_allclose(small[..., CHANNEL_SLICES["normal"]], np.broadcast_to([0, 0, 1], (4, 4, 3)), atol=1e-6)
    rough = small[..., 6]
    np.testing.assert_allclose(rough[:, :2], 0.3, atol=1e-6)
    # Averaged normal length cos(40°): slope variance (1 - L) / L added to roughness^4.
    length = np.cos(t)
    np.testing.assert_allclose(rough[:, 2:], (0.3**4 + (1 - length) / length) ** 0.25, rtol=1e-5)


def test_trivial_maps_and_bad_input():
    photo = np.random.default_rng(0).uniform(0, 1.2, (6, 5, 3)).astype(np.float32)
    maps = ff.trivial_maps(photo)
    np.testing.assert_array_equal(maps[..., CHANNEL_SLICES["diffuse"]], np.clip(photo, 0, 1))
    np.testing.assert_array_equal(maps[..., CHANNEL_SLICES["normal"]], np.broadcast_to([0, 0, 1], (6, 5, 3)))
    assert np.all(maps[..., CHANNEL_SLICES["roughness"]] == 0.5)
    assert np.all(maps[..., CHANNEL_SLICES["specular"]] == np.float32(0.04))
    with pytest.raises(ValueError, match="photo must be"):
        ff.fit_flash(photo[..., :2], maps)
    with pytest.raises(ValueError, match="maps must be"):
        ff.fit_flash(photo, maps[:4])
