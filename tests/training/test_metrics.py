"""The paper's metrics, MS-SSIM and the trivial baseline."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from surfacenet_cli.conventions import CHANNEL_SLICES, MAP_NAMES, MAPS  # noqa: E402
from surfacenet_cli.rendering import render  # noqa: E402
from surfacenet_cli.training import metrics  # noqa: E402

D, N, R, S = (CHANNEL_SLICES[m] for m in MAP_NAMES)


def material(batch: int = 2, size: int = 32, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    n = torch.cat([torch.rand(batch, 2, size, size, generator=g) - 0.5, torch.ones(batch, 1, size, size)], 1)
    return torch.cat([
        torch.rand(batch, 3, size, size, generator=g) * 0.6 + 0.2,
        n / n.norm(dim=1, keepdim=True),
        torch.rand(batch, 1, size, size, generator=g) * 0.6 + 0.2,
        torch.rand(batch, 3, size, size, generator=g) * 0.1 + 0.02,
    ], 1)


def test_identical_maps_score_zero_rmse_and_unit_msssim():
    x = material(size=64)
    out = metrics.svbrdf_metrics(x, x.clone())
    assert set(out) == set(metrics.METRIC_NAMES)
    for name in (*MAP_NAMES, "rendering"):
        assert out[name].shape == (2,)
        torch.testing.assert_close(out[name], torch.zeros(2))
    for name in MAP_NAMES:
        torch.testing.assert_close(out[f"msssim_{name}"], torch.ones(2), atol=1e-5, rtol=0)


def test_known_offsets_give_known_rmse():
    target = material()
    pred = target.clone()
    pred[:, D] += 0.1                      # every diffuse channel off by 0.1
    pred[:, R] -= 0.15                     # roughness off by 0.15
    pred[:, S.start] += 0.06               # only the red specular channel off by 0.06
    theta = 0.3                            # target normal tilted by theta about y, prediction flat
    target[:, N] = torch.tensor([math.sin(theta), 0.0, math.cos(theta)]).view(1, 3, 1, 1)
    pred[:, N] = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1)
    out = metrics.map_rmse(pred, target)
    torch.testing.assert_close(out["diffuse"], torch.full((2,), 0.1), atol=1e-6, rtol=0)
    torch.testing.assert_close(out["roughness"], torch.full((2,), 0.15), atol=1e-6, rtol=0)
    torch.testing.assert_close(out["specular"], torch.full((2,), 0.06 / math.sqrt(3)), atol=1e-6, rtol=0)
    # In the (n + 1) / 2 encoding: x differs by sin/2, z by (1 - cos)/2, y not at all.
    expected_n = math.sqrt(((math.sin(theta) / 2) ** 2 + ((1 - math.cos(theta)) / 2) ** 2) / 3)
    torch.testing.assert_close(out["normal"], torch.full((2,), expected_n), atol=1e-6, rtol=0)


def test_rmse_is_per_item_and_measured_in_clipped_encoding():
    target = material(batch=2)
    pred = target.clone()
    pred[1, D] = target[1, D] + 0.05
    pred[0, R] = 5.0  # out of range: the stored encoding clips it to 1
    out = metrics.map_rmse(pred, target)
    torch.testing.assert_close(out["diffuse"], torch.tensor([0.0, 0.05]), atol=1e-6, rtol=0)
    expected = torch.sqrt(((1.0 - target[0, R]) ** 2).mean())
    torch.testing.assert_close(out["roughness"][0], expected, atol=1e-6, rtol=0)


def test_rendering_rmse_matches_a_scene_by_scene_reference():
    target, pred = material(seed=1), material(seed=2)
    scenes = render.paper_eval_scenes()
    assert scenes.batch_size == 5
    diffs = []
    for i in range(5):
        one = scenes.select([i])
        for b in range(2):
            rp = render.render(pred[b : b + 1], one).double().clamp(0, 1).numpy()
            rt = render.render(target[b : b + 1], one).double().clamp(0, 1).numpy()
            enc = lambda x: np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)  # noqa: E731
            diffs.append((b, (enc(rp) - enc(rt)) ** 2))
    expected = [math.sqrt(np.mean([d for bb, d in diffs if bb == b])) for b in range(2)]
    got = metrics.rendering_rmse(pred, target)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-4)
    assert float(got.min()) > 0
    renders = metrics.eval_renders(target)
    assert renders.shape == (2, 5, 3, 32, 32) and 0 <= float(renders.min()) <= float(renders.max()) <= 1


def test_msssim_window_shrinks_for_small_images():
    assert metrics.msssim_window(256) == 11
    assert metrics.msssim_window(161) == 11
    assert metrics.msssim_window(160) == 9
    assert metrics.msssim_window(64) == 3
    assert metrics.msssim_window(32) is None
    x = material(size=64)
    y = x.clone()
    y[:, D] = (y[:, D] + 0.2 * torch.rand_like(y[:, D])).clamp(0, 1)
    values = metrics.map_msssim(y, x)
    assert 0 < float(values["diffuse"].max()) < 1
    torch.testing.assert_close(values["roughness"], torch.ones(2), atol=1e-5, rtol=0)
    tiny = material(size=32)
    assert torch.isnan(metrics.map_msssim(tiny, tiny)["diffuse"]).all()


def test_msssim_drops_with_noise():
    x = material(batch=1, size=64)
    scores = []
    for amount in (0.02, 0.1, 0.3):
        y = x.clone()
        y[:, D] = (y[:, D] + amount * torch.randn_like(y[:, D], generator=None)).clamp(0, 1)
        scores.append(float(metrics.map_msssim(y, x)["diffuse"][0]))
    assert scores[0] > scores[1] > scores[2]


def test_trivial_baseline_is_its_definition():
    photo = torch.rand(2, 3, 8, 12, generator=torch.Generator().manual_seed(0))
    photo[0, 0, 0, 0] = 1.3  # out of range: clipped before linearising
    base = metrics.trivial_baseline(photo)
    assert base.shape == (2, 10, 8, 12) and base.dtype == torch.float32
    p = np.clip(photo.double().numpy(), 0, 1)
    linear = np.where(p <= 0.04045, p / 12.92, ((p + 0.055) / 1.055) ** 2.4)
    np.testing.assert_allclose(base[:, D].numpy(), linear, rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(base[:, N].numpy(), np.broadcast_to(np.array([0, 0, 1.0]).reshape(1, 3, 1, 1),
                                                                      (2, 3, 8, 12)))
    np.testing.assert_allclose(base[:, R].numpy(), 0.5)
    np.testing.assert_allclose(base[:, S].numpy(), 0.04, rtol=1e-6)


def test_shape_errors_are_clear():
    with pytest.raises(ValueError, match="10"):
        metrics.map_rmse(torch.zeros(1, 9, 4, 4), torch.zeros(1, 9, 4, 4))
    with pytest.raises(ValueError, match="differ"):
        metrics.map_rmse(torch.zeros(1, 10, 4, 4), torch.zeros(1, 10, 4, 5))
    with pytest.raises(ValueError, match="photo"):
        metrics.trivial_baseline(torch.zeros(1, 4, 4, 4))


def _load_script(name: str):
    """The module ``scripts/<name>.py`` (scripts are not a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parents[2] / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_normal_signal_script_separates_placement_from_strength():
    """scripts/normal_signal.py: the truth itself correlates 1; the truth at a third of its slope
    still correlates 1 (with a lower amplitude); a shifted copy of the relief correlates ~0."""
    module = _load_script("normal_signal")

    rng = np.random.default_rng(0)
    xy = rng.normal(0.0, 0.2, (64, 64, 2))

    def unit(v):
        n = np.concatenate([v, np.ones((64, 64, 1))], -1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    true = unit(xy)
    same = module.normal_signal(true, true)
    assert same["rmse"] == pytest.approx(0.0, abs=1e-12) and same["correlation"] == pytest.approx(1.0)
    assert same["amplitude"] == pytest.approx(same["amplitude_true"])
    weak = module.normal_signal(unit(xy / 3), true)
    assert weak["correlation"] > 0.99 and weak["amplitude"] < 0.5 * weak["amplitude_true"]
    flat = np.zeros_like(true)
    flat[..., 2] = 1.0
    assert module.normal_signal(flat, true)["rmse"] == pytest.approx(same["rmse_flat"])
    shifted = module.normal_signal(np.roll(true, 17, axis=(0, 1)), true)
    assert abs(shifted["correlation"]) < 0.1 and shifted["rmse"] > same["rmse_flat"]


def test_diffuse_level_script_separates_level_from_pattern():
    """scripts/diffuse_level.py: a prediction that is the truth at half its level has level 0.5
    and no error left after the gain; one with the right level but another pattern keeps its error."""
    module = _load_script("diffuse_level")

    rng = np.random.default_rng(0)
    truth = rng.uniform(0.05, 0.8, (32, 32, 3))
    same = module.level_errors(truth, truth)
    assert same == {"rmse": pytest.approx(0.0, abs=1e-12), "level": pytest.approx(1.0),
                    "gained": pytest.approx(0.0, abs=1e-12)}
    half = module.level_errors(truth * 0.5, truth)
    assert half["level"] == pytest.approx(0.5)
    assert half["rmse"] == pytest.approx(float(np.sqrt(((truth * 0.5) ** 2).mean())))
    assert half["gained"] == pytest.approx(0.0, abs=1e-9)
    shuffled = rng.permutation(truth.reshape(-1, 3)).reshape(truth.shape)
    other = module.level_errors(shuffled, truth)
    assert other["level"] == pytest.approx(1.0)
    # The best gain can only lower the error, and a wrong pattern keeps most of it.
    assert 0.5 * other["rmse"] < other["gained"] <= other["rmse"]

    # Renderings: the truth with its albedo at half its level renders wrong as predicted, and
    # exactly right once the diffuse has its best gain; a wrong normal is not something a gain fixes.
    parts = torch.split(material(batch=1, size=64), [MAPS[m].channels for m in MAP_NAMES], 1)
    maps = {m: t[0].permute(1, 2, 0).numpy() for m, t in zip(MAP_NAMES, parts, strict=True)}
    dim = dict(maps, diffuse=maps["diffuse"] * 0.5)
    r = module.rendering_errors(dim, maps)
    assert r["rendering"] > 0.01 and r["rendering_gained"] == pytest.approx(0.0, abs=1e-5)
    tilted = dict(dim, normal=np.broadcast_to(np.float32([0.3, 0.0, 0.954]), maps["normal"].shape))
    r = module.rendering_errors(tilted, maps)
    assert r["rendering_gained"] > 0.01


def test_real_photos_script_statistics():
    """scripts/real_photos.py: the blob share, chroma ratio and metal share on maps built to have
    known values."""
    module = _load_script("real_photos")

    photo = np.broadcast_to(np.array([0.8, 0.4, 0.2]), (10, 10, 3)).copy()  # chroma 0.75
    rough = np.full((10, 10, 1), 0.5)
    rough[:2, :5] = 0.05  # 10 of 100 pixels mirror-smooth
    diffuse = np.broadcast_to(np.array([0.6, 0.45, 0.3]), (10, 10, 3)).copy()  # chroma 0.5
    specular = np.full((10, 10, 3), 0.04)
    specular[5:, :] = 0.9  # half the pixels metallic
    stats = module.map_stats(photo, {"roughness": rough, "diffuse": diffuse, "specular": specular})
    assert stats["smooth"] == pytest.approx(0.10)
    assert stats["roughness"] == pytest.approx((90 * 0.5 + 10 * 0.05) / 100)
    assert stats["chroma"] == pytest.approx(0.5 / 0.75)
    assert stats["metal"] == pytest.approx(0.5)
    grey = module.map_stats(np.full((4, 4, 3), 0.3), {"roughness": rough[:4, :4], "diffuse": diffuse[:4, :4],
                                                       "specular": specular[:4, :4]})
    assert grey["chroma"] == 1.0  # a grey photo has no colour to lose


def test_normal_correlation_matches_the_normal_signal_script_and_scores_flat_as_zero():
    script = _load_script("normal_signal")
    g = torch.Generator().manual_seed(5)
    target = torch.rand(3, 10, 16, 16, generator=g)
    n = torch.randn(3, 3, 16, 16, generator=g) * 0.3
    n[:, 2] = 1.0
    target[:, 3:6] = n / n.norm(dim=1, keepdim=True)
    pred = target.clone()
    noisy = target[:, 3:6] + 0.2 * torch.randn(3, 3, 16, 16, generator=g)
    pred[:, 3:6] = noisy / noisy.norm(dim=1, keepdim=True)
    pred[2, 3:6] = torch.tensor([0.0, 0.0, 1.0]).view(3, 1, 1)  # flat
    got = metrics.normal_correlation(pred, target)
    for i in range(3):
        expected = script.normal_signal(pred[i, 3:6].permute(1, 2, 0).numpy(), target[i, 3:6].permute(1, 2, 0).numpy())
        assert float(got[i]) == pytest.approx(expected["correlation"], abs=1e-6)
    assert float(got[2]) == 0.0 and float(got[0]) > 0.5
    assert float(metrics.normal_correlation(target, target).min()) == pytest.approx(1.0, abs=1e-6)


def test_quality_bars_pass_at_their_limits_and_fail_just_beyond():
    from surfacenet_cli.training.evaluation import EvalReport, check_bars

    def report(lighting: str, ratios: dict[str, float], corr: float) -> EvalReport:
        # Baseline 0.2 for every RMSE; the model's RMSE is ratio x baseline.
        model = {k: 0.2 * r for k, r in ratios.items()} | {"normal_corr": corr}
        base = {k: 0.2 for k in ratios} | {"normal_corr": 0.0}
        ratio = dict(ratios) | {"normal_corr": float("nan")}
        return EvalReport(lighting, rows=[], summary={"all": {"n": 1, "model": model, "baseline": base, "ratio": ratio}})

    at_limit = {m: 0.8 for m in MAP_NAMES} | {"rendering": 0.6}
    flash = check_bars(report("flash", at_limit, 0.5))
    assert [b.metric for b in flash] == [*MAP_NAMES, "rendering", "normal_corr"]
    assert all(b.passed for b in flash)
    beyond = check_bars(report("flash", at_limit | {"specular": 0.801}, 0.499))
    assert {b.metric for b in beyond if not b.passed} == {"specular", "normal_corr"}

    # Natural light: tighter map bar, a rendering bar, no correlation bar.
    natural = check_bars(report("natural", {m: 0.7 for m in MAP_NAMES} | {"rendering": 0.51}, 0.0))
    assert [b.metric for b in natural] == [*MAP_NAMES, "rendering"]
    assert [b.metric for b in natural if not b.passed] == ["rendering"]
    assert not check_bars(report("natural", {m: float("nan") for m in MAP_NAMES} | {"rendering": 0.1}, 0.0))[0].passed
