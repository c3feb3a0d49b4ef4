"""Losses: supervised L1 + MS-SSIM per map, adversarial objectives, the generator total."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytorch_msssim = pytest.importorskip("pytorch_msssim")

from surfacenet_cli.conventions import CHANNEL_SLICES, MAP_NAMES  # noqa: E402
from surfacenet_cli.training.losses import (  # noqa: E402
    ADVERSARIAL_LOSSES,
    BETA,
    adversarial_loss,
    generator_loss,
    ms_ssim_per_channel,
    supervised_loss,
)


def _maps(batch: int, size: int, seed: int = 0) -> torch.Tensor:
    """Random maps in the conventions (albedos/roughness in [0.2, 0.7], unit normals, z > 0)."""
    g = torch.Generator().manual_seed(seed)
    maps = 0.2 + 0.5 * torch.rand(batch, 10, size, size, generator=g)
    n = torch.randn(batch, 3, size, size, generator=g) * 0.3
    n[:, 2] = 1.0
    maps[:, CHANNEL_SLICES["normal"]] = n / n.norm(dim=1, keepdim=True)
    return maps


@pytest.mark.parametrize("size", [176, 64, 20, 8])
def test_identical_maps_give_zero(size):
    maps = _maps(1, size)
    total, parts = supervised_loss(maps, maps.clone())
    assert total.item() == pytest.approx(0.0, abs=1e-5)
    for name in MAP_NAMES:
        assert parts[name].item() == pytest.approx(0.0, abs=1e-5)
        assert parts[f"msssim/{name}"].item() == pytest.approx(1.0, abs=1e-5)


def test_known_offset_gives_known_l1():
    target = _maps(2, 64)
    pred = target.clone()
    pred[:, CHANNEL_SLICES["diffuse"]] += 0.1
    pred[:, CHANNEL_SLICES["roughness"]] -= 0.05
    total, parts = supervised_loss(pred, target)
    assert parts["l1/diffuse"].item() == pytest.approx(0.1, abs=1e-6)
    assert parts["l1/roughness"].item() == pytest.approx(0.05, abs=1e-6)
    assert parts["l1/specular"].item() == 0.0 and parts["l1/normal"].item() == 0.0
    expected = sum(parts[f"l1/{m}"].item() + BETA * (1 - parts[f"msssim/{m}"].item()) for m in MAP_NAMES)
    assert total.item() == pytest.approx(expected, rel=1e-6)
    assert 0.1 < total.item() < 0.1 + 0.05 + 2 * BETA  # constant offsets barely move MS-SSIM


def test_normals_compared_in_unit_encoding():
    target, pred = _maps(1, 32, seed=1), _maps(1, 32, seed=2)
    pred[:, CHANNEL_SLICES["diffuse"]] = target[:, CHANNEL_SLICES["diffuse"]]
    _, parts = supervised_loss(pred, target)
    raw = np.abs(pred[:, 3:6].double().numpy() - target[:, 3:6].double().numpy()).mean()
    assert parts["l1/normal"].item() == pytest.approx(raw / 2, rel=1e-5)  # (n + 1) / 2 halves it
    assert parts["diffuse"].item() == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("size", [176, 200])  # 200: odd sizes at coarse scales (padded pooling)
def test_ms_ssim_matches_pytorch_msssim_per_map(size):
    target = _maps(1, size, seed=3)
    pred = (target + 0.15 * torch.randn(target.shape, generator=torch.Generator().manual_seed(4))).clamp(0, 1)
    ours = ms_ssim_per_channel(pred, target)
    # Two float32 roundings of the same formula (each ~5e-6 from float64; tests/training/test_ms_ssim.py).
    for name, sl in CHANNEL_SLICES.items():
        if name == "normal":
            continue  # compared in its (n + 1) / 2 encoding inside supervised_loss
        ref = pytorch_msssim.ms_ssim(pred[:, sl], target[:, sl], data_range=1.0).item()
        assert ours[:, sl].mean().item() == pytest.approx(ref, abs=3e-5)
    _, parts = supervised_loss(pred, target)
    ref = pytorch_msssim.ms_ssim((pred[:, 3:6] + 1) / 2, (target[:, 3:6] + 1) / 2, data_range=1.0).item()
    assert parts["msssim/normal"].item() == pytest.approx(ref, abs=3e-5)


@pytest.mark.parametrize("size", [96, 40, 16, 8])
def test_small_crops_are_finite_with_gradients(size):
    target = _maps(1, size, seed=5)
    pred = _maps(1, size, seed=6).requires_grad_(True)
    total, parts = supervised_loss(pred, target)
    total.backward()
    assert torch.isfinite(total) and torch.isfinite(pred.grad).all() and pred.grad.abs().sum() > 0
    for name in MAP_NAMES:
        assert 0.0 <= parts[f"msssim/{name}"].item() < 1.0


def test_loss_is_float32_under_bf16_autocast():
    target, pred = _maps(1, 48, seed=7), _maps(1, 48, seed=8)
    ref, _ = supervised_loss(pred, target)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        total, _ = supervised_loss(pred.bfloat16(), target.bfloat16())
    assert total.dtype == torch.float32
    assert total.item() == pytest.approx(ref.item(), rel=0.02)


def test_shape_mismatch_raises():
    with pytest.raises(ValueError, match=r"\(B, 10, H, W\)"):
        supervised_loss(torch.zeros(1, 10, 8, 8), torch.zeros(1, 9, 8, 8))


def test_standard_gan_values():
    std = adversarial_loss("standard")
    zeros = torch.zeros(2, 1, 14, 14)
    assert std.discriminator(zeros, zeros).item() == pytest.approx(2 * math.log(2), rel=1e-6)
    assert std.generator(zeros).item() == pytest.approx(math.log(2), rel=1e-6)
    logits = torch.tensor([[-2.0, 0.5], [3.0, 1.0]])
    expected = float(np.mean(np.log1p(np.exp(-logits.numpy().astype(np.float64)))))  # -log sigmoid
    assert std.generator(logits).item() == pytest.approx(expected, rel=1e-6)
    assert std.discriminator(torch.full((4,), 20.0), torch.full((4,), -20.0)).item() < 1e-6


def test_lsgan_values():
    ls = adversarial_loss("lsgan")
    assert ls.discriminator(torch.ones(3, 1, 2, 2), torch.zeros(3, 1, 2, 2)).item() == 0.0
    assert ls.generator(torch.ones(5)).item() == 0.0
    fake = torch.tensor([0.0, 2.0, 0.5])
    assert ls.generator(fake).item() == pytest.approx((1 + 1 + 0.25) / 3)
    assert ls.discriminator(torch.zeros(3), fake).item() == pytest.approx(1 + (0 + 4 + 0.25) / 3)


def test_adversarial_registry_errors_and_bf16():
    assert set(ADVERSARIAL_LOSSES) == {"standard", "lsgan"}
    with pytest.raises(ValueError, match="valid: standard, lsgan"):
        adversarial_loss("wgan")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        value = adversarial_loss("standard").generator(torch.zeros(2, 1, 14, 14, dtype=torch.bfloat16))
    assert value.dtype == torch.float32


def test_generator_loss_combines_streams_and_reaches_both():
    sup = torch.tensor(1.5, requires_grad=True)
    synthetic = torch.zeros(2, 1, 14, 14, requires_grad=True)
    real = torch.full((2, 1, 14, 14), 1.0, requires_grad=True)
    total, adv = generator_loss(sup, [synthetic, real], alpha=0.2)
    std = adversarial_loss("standard").generator
    expected_adv = (std(synthetic).item() + std(real).item()) / 2
    assert adv.item() == pytest.approx(expected_adv, rel=1e-6)
    assert total.item() == pytest.approx(1.5 + 0.2 * expected_adv, rel=1e-6)
    total.backward()
    assert synthetic.grad.abs().sum() > 0 and real.grad.abs().sum() > 0 and sup.grad.item() == 1.0
    only_sup, zero = generator_loss(sup, [], alpha=0.2)
    assert only_sup is sup and zero.item() == 0.0


def test_map_weights_scale_each_map_term():
    target, pred = _maps(2, 64, seed=3), _maps(2, 64, seed=4)
    plain, parts = supervised_loss(pred, target)
    weights = {"normal": 4.0, "specular": 0.0}
    weighted, weighted_parts = supervised_loss(pred, target, weights=weights)
    expected = sum(weights.get(m, 1.0) * parts[m].item() for m in MAP_NAMES)
    assert weighted.item() == pytest.approx(expected, rel=1e-6)
    assert weighted.item() != pytest.approx(plain.item(), rel=1e-3)
    for m in MAP_NAMES:  # the reported parts stay unweighted, comparable across runs
        assert weighted_parts[m].item() == pytest.approx(parts[m].item(), rel=1e-6)
    pred.requires_grad_(True)
    total, _ = supervised_loss(pred, target, weights={"normal": 0.0, "diffuse": 0.0, "roughness": 0.0})
    total.backward()
    grad = pred.grad.abs().sum(dim=(0, 2, 3))
    assert float(grad[CHANNEL_SLICES["specular"]].min()) > 0
    assert float(grad[: CHANNEL_SLICES["specular"].start].max()) == 0.0


def test_unknown_map_weight_raises():
    maps = _maps(1, 32)
    with pytest.raises(ValueError, match="unknown map weight.*albedo"):
        supervised_loss(maps, maps, weights={"albedo": 2.0})


def test_rendering_loss_zero_for_equal_maps_and_driven_by_normals():
    from surfacenet_cli.rendering.render import render
    from surfacenet_cli.rendering.scenes import relighting_scenes, sample_scenes
    from surfacenet_cli.training.losses import RENDER_LOG_EPS, rendering_loss

    g = torch.Generator().manual_seed(0)
    target = _maps(2, 32, seed=5)
    scenes = [relighting_scenes(2, generator=g), sample_scenes(2, generator=g, natural_fraction=1.0)]
    assert rendering_loss(target, target.clone(), scenes).item() == pytest.approx(0.0, abs=1e-7)
    # Only the normals differ (flat prediction): the loss sees them, and its value is the mean
    # over scenes of the log-render L1, recomputed here in float64.
    pred = target.clone()
    pred[:, CHANNEL_SLICES["normal"]] = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1)
    pred.requires_grad_(True)
    value = rendering_loss(pred, target, scenes)
    expected = np.mean([
        (torch.log(render(pred.detach().double(), s) + RENDER_LOG_EPS)
         - torch.log(render(target.double(), s) + RENDER_LOG_EPS)).abs().mean().item() for s in scenes])
    assert value.item() == pytest.approx(expected, rel=1e-4) and value.item() > 1e-3
    value.backward()
    assert float(pred.grad[:, CHANNEL_SLICES["normal"]].abs().sum()) > 0
    with pytest.raises(ValueError, match="at least one scene"):
        rendering_loss(pred, target, [])
