"""Renderer, scenes and photo pipeline: against a float64 NumPy reference, analytic values and properties."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from surfacenet_cli.rendering import render as R


@pytest.fixture
def device() -> torch.device:
    return torch.device("cpu")


def random_svbrdf(b: int, h: int, w: int, *, seed: int, tilt: float = 0.6, dtype=torch.float32) -> torch.Tensor:
    """Random maps in the conventions; strongly tilted normals so that some pixels face away from lights."""
    g = torch.Generator().manual_seed(seed)
    diffuse = 0.05 + 0.9 * torch.rand(b, 3, h, w, generator=g)
    n = torch.randn(b, 3, h, w, generator=g) * tilt
    n[:, 2] = n[:, 2].abs() + 0.3
    n = n / n.norm(dim=1, keepdim=True)
    rough = 0.1 + 0.85 * torch.rand(b, 1, h, w, generator=g)
    spec = 0.02 + 0.9 * torch.rand(b, 3, h, w, generator=g)
    return torch.cat([diffuse, n, rough, spec], 1).to(dtype)


def numpy_render(svbrdf: np.ndarray, camera: np.ndarray, lights: list[tuple[np.ndarray, np.ndarray, np.ndarray, float]],
                 dir_lights: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Independent float64 reference for one item: (10, H, W) maps -> (3, H, W) radiance.

    lights: (position, RGB intensity, axis, cone exponent); dir_lights: (direction, RGB irradiance).
    """
    _, h, w = svbrdf.shape
    pitch = 2.0 / max(h, w)
    out = np.zeros((3, h, w))
    for i in range(h):
        for j in range(w):
            p = np.array([(j - (w - 1) / 2) * pitch, -(i - (h - 1) / 2) * pitch, 0.0])
            rho = np.clip(svbrdf[0:3, i, j], 0, 1)
            n = svbrdf[3:6, i, j] / np.linalg.norm(svbrdf[3:6, i, j])
            a = max(np.clip(svbrdf[6, i, j], 0, 1) ** 2, R.ALPHA_MIN)
            f0 = np.clip(svbrdf[7:10, i, j], 0, 1)
            v = (camera - p) / np.linalg.norm(camera - p)
            sources = []
            for pos, inten, axis, expo in lights:
                d = pos - p
                dist = np.linalg.norm(d)
                l_dir = d / dist
                cone = max(-l_dir @ (axis / np.linalg.norm(axis)), 1e-12) ** expo
                sources.append((l_dir, inten / dist**2 * cone))
            for direction, irr in dir_lights:
                sources.append((direction / np.linalg.norm(direction), irr))
            for l_dir, e in sources:
                nl = n @ l_dir
                if nl <= 0:
                    continue
                hv = (l_dir + v) / np.linalg.norm(l_dir + v)
                nh, nv, vh = n @ hv, max(n @ v, 0.0), min(max(v @ hv, 0.0), 1.0)
                dist_d = a * a / (math.pi * (nh * nh * (a * a - 1) + 1) ** 2) if nh > 0 else 0.0
                fres = f0 + (1 - f0) * (1 - vh) ** 5
                k = a / 2
                vis = 1 / ((nl * (1 - k) + k) * (nv * (1 - k) + k))
                brdf = rho * (1 - f0) / math.pi + dist_d * fres * vis / 4
                out[:, i, j] += brdf * e * nl
    return out


def mixed_scene(b: int, *, seed: int, dtype=torch.float32) -> R.Scene:
    """Two point lights (one a cone light low over the patch) and two directional lights."""
    g = torch.Generator().manual_seed(seed)
    cam = torch.cat([torch.rand(b, 2, generator=g) - 0.5, 2 + torch.rand(b, 1, generator=g)], 1)
    pos = torch.stack([
        torch.cat([torch.rand(b, 2, generator=g) - 0.5, 1.5 + torch.rand(b, 1, generator=g)], 1),
        torch.cat([torch.rand(b, 2, generator=g) * 4 - 2, 0.3 + 0.2 * torch.rand(b, 1, generator=g)], 1),
    ], 1)
    inten = 1 + 5 * torch.rand(b, 2, 3, generator=g)
    axis = torch.tensor([[0.0, 0.0, -1.0], [0.3, 0.2, -1.0]]).expand(b, 2, 3).clone()
    expo = torch.tensor([0.0, 2.5]).expand(b, 2).clone()
    dirs = torch.tensor([[0.2, 0.1, 1.0], [-0.9, 0.3, 0.25]])
    dirs = (dirs / dirs.norm(dim=1, keepdim=True)).expand(b, 2, 3).clone()
    irr = torch.rand(b, 2, 3, generator=g)
    return R.Scene(cam, pos, inten, axis, expo, dirs, irr).to(dtype=dtype)


def scene_lists(scene: R.Scene, i: int):
    s = scene.to(dtype=torch.float64)
    lights = [(s.light_pos[i, k].numpy(), s.light_intensity[i, k].numpy(), s.light_axis[i, k].numpy(),
               float(s.light_exponent[i, k])) for k in range(s.light_pos.shape[1])]
    dirs = [(s.dir_direction[i, k].numpy(), s.dir_irradiance[i, k].numpy()) for k in range(s.dir_direction.shape[1])]
    return s.camera[i].numpy(), lights, dirs


def test_matches_numpy_reference():
    x = random_svbrdf(2, 6, 5, seed=1, dtype=torch.float64)
    scene = mixed_scene(2, seed=2, dtype=torch.float64)
    out = R.render(x, scene)
    for i in range(2):
        cam, lights, dirs = scene_lists(scene, i)
        ref = numpy_render(x[i].numpy(), cam, lights, dirs)
        assert np.count_nonzero(ref) > 0
        np.testing.assert_allclose(out[i].numpy(), ref, rtol=1e-5, atol=1e-12)


def test_float32_matches_reference_closely():
    x = random_svbrdf(1, 8, 8, seed=3)
    scene = mixed_scene(1, seed=4)
    out = R.render(x, scene).double()
    cam, lights, dirs = scene_lists(scene, 0)
    ref = numpy_render(x[0].double().numpy(), cam, lights, dirs)
    np.testing.assert_allclose(out[0].numpy(), ref, rtol=2e-4, atol=1e-6)


def test_some_pixels_face_away_from_the_grazing_light():
    # The gradcheck inputs below must cross the n·l clamp: check that they do.
    x = random_svbrdf(1, 4, 4, seed=5, dtype=torch.float64)
    scene = mixed_scene(1, seed=6, dtype=torch.float64)
    n = x[0, 3:6]
    to_light = scene.light_pos[0, 1][:, None, None] - R.surface_points(4, 4, dtype=torch.float64)
    nl = (n * to_light).sum(0)
    assert (nl < 0).any() and (nl > 0).any()


def test_gradcheck_float64():
    x = random_svbrdf(1, 4, 4, seed=5, dtype=torch.float64).requires_grad_(True)
    base = mixed_scene(1, seed=6, dtype=torch.float64)
    cam = base.camera.clone().requires_grad_(True)
    pos = base.light_pos.clone().requires_grad_(True)
    inten = base.light_intensity.clone().requires_grad_(True)
    irr = base.dir_irradiance.clone().requires_grad_(True)

    def fn(x, cam, pos, inten, irr):
        scene = R.Scene(cam, pos, inten, base.light_axis, base.light_exponent, base.dir_direction, irr)
        return R.render(x, scene)

    assert torch.autograd.gradcheck(fn, (x, cam, pos, inten, irr), eps=1e-6, atol=1e-5, rtol=1e-4)


def white_lambert(h: int = 1, w: int = 1) -> torch.Tensor:
    x = torch.zeros(1, 10, h, w)
    x[:, 0:3] = 1.0
    x[:, 5] = 1.0
    x[:, 6] = 0.5
    return x


def test_white_lambertian_under_unit_point_light_at_normal_incidence():
    # Camera and light straight above the pixel: v·h = 1, so Schlick with F0 = 0 gives F = 0.
    scene = R.flash_scene(1, camera_xy=(0.0, 0.0), fov_deg=2 * math.degrees(math.atan(1.0)),
                          intensity=1.0)  # camera at height 1, flash co-located: E = 1 / 1²
    out = R.render(white_lambert(), scene)
    np.testing.assert_allclose(out.numpy().ravel(), [1 / math.pi] * 3, rtol=1e-6)


def test_white_lambertian_under_unit_directional_light():
    scene = R.Scene(
        camera=torch.tensor([[0.0, 0.0, 3.0]]), light_pos=torch.zeros(1, 0, 3), light_intensity=torch.zeros(1, 0, 3),
        light_axis=torch.zeros(1, 0, 3), light_exponent=torch.zeros(1, 0),
        dir_direction=torch.tensor([[[0.0, 0.0, 1.0]]]), dir_irradiance=torch.ones(1, 1, 3),
    )
    np.testing.assert_allclose(R.render(white_lambert(), scene).numpy().ravel(), [1 / math.pi] * 3, rtol=1e-6)


def test_inverse_square_falloff():
    x = white_lambert()
    near = R.render(x, R.flash_scene(1, fov_deg=90.0, intensity=1.0))  # height 1
    far = R.render(x, R.flash_scene(1, fov_deg=2 * math.degrees(math.atan(0.5)), intensity=1.0))  # height 2
    np.testing.assert_allclose((far / near).numpy(), 0.25, rtol=1e-6)


def test_mirror_peak_at_half_vector_point():
    size = 128
    x = torch.zeros(1, 10, size, size)
    x[:, 5] = 1.0
    x[:, 6] = 0.06
    x[:, 7:10] = 1.0
    cam, light = torch.tensor([0.1, 0.2, 3.0]), torch.tensor([0.7, -0.4, 2.0])
    scene = R.Scene(cam[None], light[None, None], torch.ones(1, 1, 3) * 5, torch.tensor([[[0.0, 0.0, -1.0]]]),
                    torch.zeros(1, 1), torch.zeros(1, 0, 3), torch.zeros(1, 0, 3))
    out = R.render(x, scene)[0, 0]
    # Mirror point: where the half vector of (light, camera) is the normal +z.
    expect = (light[:2] * cam[2] + cam[:2] * light[2]) / (light[2] + cam[2])
    row, col = divmod(int(torch.argmax(out)), size)
    pts = R.surface_points(size, size)
    peak = pts[:2, row, col]
    assert torch.allclose(peak, expect, atol=1.5 * 2 / size), (peak, expect)


def reflected_flux(x: torch.Tensor, light_dir: torch.Tensor, n_theta: int = 90, n_phi: int = 180) -> float:
    """∫ L_o cos θ_o dω_o over the hemisphere for a 1-pixel material under unit directional irradiance."""
    th = (torch.arange(n_theta, dtype=torch.float64) + 0.5) * (math.pi / 2 / n_theta)
    ph = (torch.arange(n_phi, dtype=torch.float64) + 0.5) * (2 * math.pi / n_phi)
    tt, pp = torch.meshgrid(th, ph, indexing="ij")
    dirs = torch.stack([torch.sin(tt) * torch.cos(pp), torch.sin(tt) * torch.sin(pp), torch.cos(tt)], -1).reshape(-1, 3)
    b = dirs.shape[0]
    scene = R.Scene(
        camera=dirs * 1e6, light_pos=torch.zeros(b, 0, 3), light_intensity=torch.zeros(b, 0, 3),
        light_axis=torch.zeros(b, 0, 3), light_exponent=torch.zeros(b, 0),
        dir_direction=light_dir.reshape(1, 1, 3).expand(b, 1, 3).double(), dir_irradiance=torch.ones(b, 1, 3, dtype=torch.float64),
    )
    rad = R.render(x.double().expand(b, -1, -1, -1), scene)[:, 1, 0, 0]
    d_omega = (torch.sin(tt) * (math.pi / 2 / n_theta) * (2 * math.pi / n_phi)).reshape(-1)
    return float((rad * dirs[:, 2] * d_omega).sum())


@pytest.mark.parametrize(("kind", "theta_deg"), [
    ("metal", 0.0), ("metal", 40.0), ("metal", 75.0), ("metal", 85.0),
    ("dielectric", 0.0), ("dielectric", 40.0), ("diffuse", 0.0), ("diffuse", 40.0),
])
@pytest.mark.parametrize("roughness", [0.35, 0.7, 1.0])
def test_reflected_energy_never_exceeds_incident(kind: str, theta_deg: float, roughness: float):
    # White-furnace-like bound: reflected flux <= incident flux. It holds for the microfacet lobe at
    # every incidence; the Lambert term is only scaled by (1 - F0), not by the grazing Fresnel, so
    # a white diffuse material gains a few % at grazing incidence (> 60°): not tested there.
    x = torch.zeros(1, 10, 1, 1)
    x[:, 5] = 1.0
    x[:, 6] = roughness
    if kind == "diffuse":
        x[:, 0:3] = 1.0
    elif kind == "metal":
        x[:, 7:10] = 1.0
    else:
        x[:, 0:3] = 0.9
        x[:, 7:10] = 0.04
    t = math.radians(theta_deg)
    incident = math.cos(t)  # unit irradiance on a surface facing the light, tilted by theta
    flux = reflected_flux(x, torch.tensor([math.sin(t), 0.0, math.cos(t)]))
    assert flux <= incident * 1.003
    if kind == "diffuse" and theta_deg == 0.0:
        assert flux == pytest.approx(incident, rel=3e-3)  # white Lambertian reflects everything


def test_bf16_autocast_close_to_fp32():
    x = random_svbrdf(2, 16, 16, seed=7).bfloat16()
    scene = R.sample_scenes(2, generator=torch.Generator().manual_seed(0), natural_fraction=0.5)
    ref = R.render(x.float(), scene)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = R.render(x, scene)
        photo = R.to_photo(out)
    assert out.dtype == torch.float32 and photo.dtype == torch.float32
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)


def test_renderer_module_and_shape_errors():
    x = random_svbrdf(1, 8, 8, seed=8)
    scene = R.flash_scene(1)
    torch.testing.assert_close(R.Renderer()(x, scene), R.render(x, scene))
    with pytest.raises(ValueError, match="svbrdf must be"):
        R.render(x[:, :9], scene)
    with pytest.raises(ValueError, match="scene batch"):
        R.render(x, R.flash_scene(2))
    with pytest.raises(ValueError, match="camera must be"):
        R.Scene(torch.zeros(1, 2), *[getattr(scene, f) for f in ("light_pos", "light_intensity", "light_axis",
                                                                    "light_exponent", "dir_direction", "dir_irradiance")])


def test_non_square_image_keeps_square_pixels():
    pts = R.surface_points(4, 8)
    assert pts.shape == (3, 4, 8)
    assert torch.allclose(pts[0, 0, 1] - pts[0, 0, 0], pts[1, 0, 0] - pts[1, 1, 0])
    assert float(pts[0].max()) == pytest.approx(1 - 1 / 8)
    assert float(pts[1, 0, 0]) > 0  # row 0 is the top: y up


# ---------------------------------------------------------------------------------------- scenes


def test_natural_scenes_are_deterministic_per_seed_and_normalised():
    a = R.natural_scene(3, generator=torch.Generator().manual_seed(11))
    b = R.natural_scene(3, generator=torch.Generator().manual_seed(11))
    c = R.natural_scene(3, generator=torch.Generator().manual_seed(12))
    for f in ("camera", "light_pos", "light_intensity", "dir_direction", "dir_irradiance"):
        assert torch.equal(getattr(a, f), getattr(b, f))
    assert not torch.equal(a.dir_irradiance, c.dir_irradiance)
    scene = R.natural_scene(4, generator=torch.Generator().manual_seed(3), irradiance=2.0)
    # Flat irradiance at the patch centre: sky + sun + lamps add up to the requested value.
    e_dir = (scene.dir_irradiance * scene.dir_direction[..., 2:3].clamp_min(0)).sum(1)
    d = scene.light_pos
    e_pts = (scene.light_intensity * (d[..., 2:3] / d.norm(dim=-1, keepdim=True)) / (d**2).sum(-1, keepdim=True)).sum(1)
    torch.testing.assert_close((e_dir + e_pts)[:, 1], torch.full((4,), 2.0), rtol=1e-4, atol=1e-5)
    assert (scene.dir_direction[..., 2] > 0).all()


def test_sample_scenes_mix_and_determinism():
    def draw(seed: int, frac: float, spread: R.FlashSpread = R.DEFAULT_FLASH_SPREAD) -> R.Scene:
        return R.sample_scenes(8, generator=torch.Generator().manual_seed(seed), natural_fraction=frac, spread=spread)

    a, b = draw(1, 0.5), draw(1, 0.5)
    assert torch.equal(a.light_pos, b.light_pos) and torch.equal(a.dir_irradiance, b.dir_irradiance)
    no_ambient = replace(R.DEFAULT_FLASH_SPREAD, ambient_probability=0.0)
    assert draw(2, 0.0, no_ambient).dir_direction.shape[1] == 0
    with_ambient = draw(2, 0.0, replace(R.DEFAULT_FLASH_SPREAD, ambient_probability=1.0))
    assert with_ambient.dir_direction.shape[1] == 1 and (with_ambient.dir_irradiance > 0).all()
    natural = draw(2, 1.0)
    sky_lights = (natural.dir_irradiance.sum(-1) > 0).sum(1)
    assert (sky_lights > 2).all()
    mixed_sky = (a.dir_irradiance.sum(-1) > 0).sum(1) > 2
    assert mixed_sky.any() and (~mixed_sky).any()
    with pytest.raises(ValueError, match="natural_fraction"):
        draw(0, 1.5)


def test_ambient_light_follows_the_spread():
    spread = replace(R.DEFAULT_FLASH_SPREAD, ambient_probability=1.0, ambient_log_ratio_mean=-2.0,
                     ambient_log_ratio_std=0.0, log_irradiance_std=0.0)
    s = R.sample_scenes(16, generator=torch.Generator().manual_seed(4), spread=spread)
    e_flash = s.light_intensity.sum(1)[:, 1] / s.light_pos[:, 0, 2] ** 2
    torch.testing.assert_close(s.dir_irradiance[:, 0, 1] / e_flash, torch.full((16,), math.exp(-2.0)), rtol=1e-4, atol=0)
    torch.testing.assert_close(s.dir_direction.norm(dim=-1), torch.ones(16, 1))


def test_sample_scenes_follow_the_spread():
    spread = R.FlashSpread(offset_xy_mean=(0.3, -0.2), offset_xy_std=(0.01, 0.01), camera_xy_std=0.0,
                           height_ratio_std=0.0, log_irradiance_std=0.0, disc_probability=0.0)
    s = R.sample_scenes(64, generator=torch.Generator().manual_seed(0), spread=spread)
    offset = s.light_pos[:, 0, :2] - s.camera[:, :2]
    torch.testing.assert_close(offset.mean(0), torch.tensor([0.3, -0.2]), atol=5e-3, rtol=0)
    e = s.light_intensity[:, 0, 1] / s.light_pos[:, 0, 2] ** 2
    torch.testing.assert_close(e.log(), torch.full((64,), spread.log_irradiance_mean), atol=1e-4, rtol=0)
    fov = 2 * torch.rad2deg(torch.atan(1 / s.camera[:, 2]))
    assert (fov >= spread.fov_range_deg[0] - 1e-3).all() and (fov <= spread.fov_range_deg[1] + 1e-3).all()


def test_paper_eval_scenes_centre_and_quadrants():
    s = R.paper_eval_scenes()
    assert s.batch_size == 5
    torch.testing.assert_close(s.camera[:, :2], torch.tensor([[0, 0], [-0.5, 0.5], [0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]]))
    torch.testing.assert_close(s.light_pos[:, 0], s.camera)  # co-located flash
    both = R.concat_scenes([s, R.natural_scene(1, generator=torch.Generator().manual_seed(0))])
    assert both.batch_size == 6 and both.light_intensity[:5, 1:].abs().sum() == 0
    assert R.make_scene("paper_eval").batch_size == 5
    with pytest.raises(ValueError, match="valid scenes: flash, natural, paper_eval"):
        R.make_scene("studio")


def test_disc_flash_shares_intensity():
    point = R.flash_scene(1, intensity=10.0)
    disc = R.flash_scene(1, intensity=10.0, disc_points=7, disc_radius=0.02)
    assert disc.light_pos.shape == (1, 7, 3)
    torch.testing.assert_close(disc.light_intensity.sum(1), point.light_intensity.sum(1))


# ---------------------------------------------------------------------------------------- photo


def test_srgb_transfer_functions():
    x = torch.tensor([0.0, 0.0031308, 0.18, 0.5, 1.0])
    expect = torch.tensor([0.0, 0.04045, 0.461356, 0.735357, 1.0])
    torch.testing.assert_close(R.linear_to_srgb(x), expect, atol=1e-5, rtol=0)
    y = torch.linspace(0, 1, 101)
    torch.testing.assert_close(R.linear_to_srgb(R.srgb_to_linear(y)), y, atol=1e-6, rtol=0)


def test_srgb_gradient_finite_at_zero():
    x = torch.tensor([0.0, 1e-5, 0.5], requires_grad=True)
    R.linear_to_srgb(x).sum().backward()
    assert torch.isfinite(x.grad).all()


def test_to_photo_range_quantisation_and_determinism():
    g = torch.Generator().manual_seed(0)
    rad = torch.rand(2, 3, 20, 24, generator=g) * 1.5
    params = R.sample_photo_params(2, generator=torch.Generator().manual_seed(1), jpeg_probability=1.0)
    a = R.to_photo(rad, **params.as_kwargs(), generator=torch.Generator().manual_seed(5))
    b = R.to_photo(rad, **params.as_kwargs(), generator=torch.Generator().manual_seed(5))
    assert torch.equal(a, b)
    assert a.min() >= 0 and a.max() <= 1 and a.dtype == torch.float32
    codes = a * 255
    torch.testing.assert_close(codes, codes.round(), atol=1e-4, rtol=0)
    plain = R.to_photo(rad, quantize=False)
    torch.testing.assert_close(plain, R.linear_to_srgb(rad.clamp(0, 1)))


def test_to_photo_exposure_and_white_balance():
    rad = torch.full((1, 3, 4, 4), 0.2)
    out = R.to_photo(rad, exposure=2.0, white_balance=(1.5, 1.0, 0.5), quantize=False)
    expect = R.linear_to_srgb(torch.tensor([0.6, 0.4, 0.2]))
    torch.testing.assert_close(out[0, :, 0, 0], expect)


def test_highlight_protection_limits_the_clipped_share():
    """10 % of the pixels at ``level``, the rest at 0.25 (red channel brighter, so the brightest
    channel decides); the gains follow from the budget and the darkening floor."""

    def photo(level: float, budget) -> torch.Tensor:
        rad = torch.full((1, 3, 10, 10), 0.25)
        rad[0, 0, :1, :] = level  # 10 of 100 pixels, red only
        rad[0, 1:, :1, :] = 0.5 * level
        return R.srgb_to_linear(R.to_photo(rad, clip_budget=budget, quantize=False))

    halved = photo(2.0, 0.05)  # more than 5 % would clip: gain 1 / 2 brings the glint to 1
    torch.testing.assert_close(halved[0, :, 0, 0], torch.tensor([1.0, 0.5, 0.5]))
    torch.testing.assert_close(halved[0, :, 5, 5], torch.full((3,), 0.125))
    assert float((halved.amax(1) > 1 - 1e-6).float().mean()) == pytest.approx(0.10)  # at 1, none above
    kept = photo(2.0, 0.2)  # 10 % clipped is within budget: untouched
    torch.testing.assert_close(kept[0, :, 5, 5], torch.full((3,), 0.25))
    torch.testing.assert_close(kept[0, :, 0, 0], torch.tensor([1.0, 1.0, 1.0]))
    floored = photo(12.0, 0.05)  # a 12x glint: darkened by the floor only, and still clips
    gain = 1.0 / R.MAX_HIGHLIGHT_DARKENING
    torch.testing.assert_close(floored[0, :, 5, 5], torch.full((3,), 0.25 * gain))
    torch.testing.assert_close(floored[0, :, 0, 0], torch.ones(3))
    torch.testing.assert_close(photo(2.0, None)[0, :, 5, 5], torch.full((3,), 0.25))
    # The default camera draws a budget per item, from its own last draw.
    params = R.sample_photo_params(4, generator=torch.Generator().manual_seed(0))
    assert params.clip_budget.shape == (4,) and bool(((params.clip_budget >= 1e-4) & (params.clip_budget <= 3e-2)).all())
    off = R.sample_photo_params(4, generator=torch.Generator().manual_seed(0), clip_budget_range=None)
    assert off.clip_budget is None and torch.equal(off.exposure, params.exposure)


def test_noise_level():
    rad = torch.full((1, 3, 64, 64), 1.0 / 0.9 - 0.1 / 0.9)  # 0.9·x + 0.1 = 1 -> std = noise_std
    out = R.to_photo(rad * 0.5, noise_std=0.0, quantize=False)
    noisy = R.to_photo(rad * 0.5, noise_std=0.02, quantize=False, generator=torch.Generator().manual_seed(0))
    lin_noise = R.srgb_to_linear(noisy) - R.srgb_to_linear(out)
    expect = 0.02 * math.sqrt(0.9 * 0.5 + 0.1)
    assert float(lin_noise.std()) == pytest.approx(expect, rel=0.05)


def test_jpeg_properties():
    g = torch.Generator().manual_seed(0)
    flat = torch.full((1, 3, 16, 16), 0.4)
    torch.testing.assert_close(R.jpeg_compress(flat, 50), flat, atol=2.5 / 255, rtol=0)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, 37), torch.linspace(0, 1, 45), indexing="ij")
    smooth = torch.stack([xx, yy, 0.5 * (xx + yy)])[None]
    hi = R.jpeg_compress(smooth, 95)
    lo = R.jpeg_compress(smooth, 10)
    err_hi = float((hi - smooth).pow(2).mean().sqrt())
    err_lo = float((lo - smooth).pow(2).mean().sqrt())
    assert err_hi < 0.01 and err_lo > 2 * err_hi
    assert hi.shape == smooth.shape
    noise = torch.rand(2, 3, 24, 24, generator=g)
    q = R.jpeg_compress(noise, torch.tensor([0, 30]))
    assert torch.equal(q[0], noise[0])  # quality 0: untouched
    assert float((q[1] - noise[1]).abs().mean()) > 0.02
    x = noise.clone().requires_grad_(True)
    R.jpeg_compress(x, 30).sum().backward()
    torch.testing.assert_close(x.grad, torch.ones_like(x))  # straight-through


def test_relighting_scenes_light_the_centre_like_the_flash_spread():
    from surfacenet_cli.rendering.scenes import DEFAULT_FLASH_SPREAD, relighting_scenes

    g = torch.Generator().manual_seed(0)
    scenes = relighting_scenes(4000, generator=g)
    pos = scenes.light_pos[:, 0]
    assert pos[:, :2].abs().max() <= 1.5 and pos[:, 2].min() >= 0.5 and pos[:, 2].max() <= 3.0
    assert (scenes.camera[:, :2] == 0).all()
    # Irradiance of the point light at the patch centre, ln(I / |p|²), follows the flash spread.
    log_e = torch.log(scenes.light_intensity[:, 0, 1] / (pos**2).sum(1))
    assert float(log_e.mean()) == pytest.approx(DEFAULT_FLASH_SPREAD.log_irradiance_mean, abs=0.03)
    assert float(log_e.std()) == pytest.approx(DEFAULT_FLASH_SPREAD.log_irradiance_std, abs=0.03)
    again = relighting_scenes(4000, generator=torch.Generator().manual_seed(0))
    assert torch.equal(again.light_pos, scenes.light_pos)


def test_unit_vectors_match_f_normalize_in_float64():
    from surfacenet_cli.rendering.render import _unit

    g = torch.Generator().manual_seed(3)
    x = torch.randn(2, 4, 3, 5, 5, generator=g, dtype=torch.float64)
    x[0, 0, :, 0, 0] = 0.0  # a zero vector stays zero, as with F.normalize's eps
    x[1, 2, :, 1, 1] = 1e-14
    for dim in (2, -1):
        expected = torch.nn.functional.normalize(x, dim=dim, eps=1e-12)
        torch.testing.assert_close(_unit(x, dim), expected, rtol=1e-12, atol=1e-14)
    y = torch.randn(3, 3, 4, 4, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: _unit(t, 1), (y,))
