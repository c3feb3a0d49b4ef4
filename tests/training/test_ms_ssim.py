"""The fast MS-SSIM (analytic backward, channels-last filtering) against independent references.

References: ``pytorch_msssim.ms_ssim`` itself (5 scales, from 176 px) and, for the reduced-scale
rule of smaller crops, the autograd implementation it replaced
(:mod:`surfacenet_cli.training._msssim_reference`, pytorch-msssim's ``_ssim`` + autograd).

Tolerances. In float64 the two agree to ~1e-9: not exactly, because the fast version lets the
constants C1, C2 ride through the Gaussian, whose float32-normalised weights sum to 1 only to
~1e-7 (C2·1e-7 ≈ 1e-10 per pixel). In float32 both carry the same rounding error against a
float64 evaluation (measured: ≤ 9e-6 in value at 176-256 px, ≤ 2.3e-4 of max |grad| in the
gradient, for either implementation): value tests allow 3e-5, gradient tests 1e-3 of max |grad|.
"""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
pytorch_msssim = pytest.importorskip("pytorch_msssim")

from surfacenet_cli.training._msssim_reference import reference_ms_ssim_per_channel  # noqa: E402
from surfacenet_cli.training.losses import _scales, ms_ssim_per_channel  # noqa: E402


def _pair(shape: tuple[int, ...], noise: float, seed: int, dtype=torch.float32):
    """A target in [0, 1] and a noisy prediction of it, clamped to [0, 1]."""
    g = torch.Generator().manual_seed(seed)
    y = torch.rand(shape, generator=g, dtype=torch.float64)
    x = (y + noise * torch.randn(shape, generator=g, dtype=torch.float64)).clamp(0, 1)
    return x.to(dtype), y.to(dtype)


def _per_channel_pytorch_msssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return torch.stack([pytorch_msssim.ms_ssim(x[:, c:c + 1], y[:, c:c + 1], data_range=1.0, size_average=False)
                        for c in range(x.shape[1])], dim=1)


@pytest.mark.parametrize("size", [176, 192, 256])
def test_values_match_pytorch_msssim_with_five_scales(size):
    assert _scales(size) == (5, 11)
    for dtype, atol in ((torch.float64, 1e-8), (torch.float32, 3e-5)):
        x, y = _pair((2, 4, size, size), noise=0.15, seed=size, dtype=dtype)
        ours = ms_ssim_per_channel(x, y)
        assert ours.shape == (2, 4) and ours.dtype == dtype
        torch.testing.assert_close(ours, _per_channel_pytorch_msssim(x, y), atol=atol, rtol=0)


@pytest.mark.parametrize("shape", [(2, 3, 128, 128), (2, 3, 64, 64), (1, 2, 200, 200), (1, 2, 37, 45),
                                   (2, 2, 20, 20), (1, 3, 8, 8), (1, 2, 5, 7)])
def test_values_match_the_reference_under_the_reduced_scale_rule(shape):
    # 128: 4 scales, 64: 3, 37x45: 2 (odd sides, padded pooling), 20: 1; 8 and 5x7: one scale with a
    # window of the crop size; 200: odd sides at the coarse scales.
    for noise in (0.02, 0.3):
        for dtype, atol in ((torch.float64, 1e-8), (torch.float32, 3e-5)):
            x, y = _pair(shape, noise=noise, seed=sum(shape), dtype=dtype)
            torch.testing.assert_close(ms_ssim_per_channel(x, y), reference_ms_ssim_per_channel(x, y),
                                       atol=atol, rtol=0)


def test_identical_images_score_one_and_differences_score_less():
    x, y = _pair((2, 3, 64, 64), noise=0.1, seed=1)
    assert torch.equal(ms_ssim_per_channel(y, y.clone()), torch.ones(2, 3))  # exactly, see forward()
    scores = [ms_ssim_per_channel(*_pair((2, 3, 64, 64), noise=n, seed=1)).mean().item() for n in (0.02, 0.1, 0.3)]
    assert 1.0 > scores[0] > scores[1] > scores[2] > 0.0


@pytest.mark.parametrize("which", ["x", "y", "both"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_gradients_match_the_reference_autograd(which, dtype):
    x, y = _pair((2, 3, 128, 128), noise=0.15, seed=7, dtype=dtype)
    weights = torch.rand(2, 3, generator=torch.Generator().manual_seed(8), dtype=dtype)  # not a plain mean
    grads = []
    for fn in (ms_ssim_per_channel, reference_ms_ssim_per_channel):
        xs = x.clone().requires_grad_(which in ("x", "both"))
        ys = y.clone().requires_grad_(which in ("y", "both"))
        (fn(xs, ys) * weights).sum().backward()
        grads.append([t.grad for t in (xs, ys)])
    (fast_x, fast_y), (ref_x, ref_y) = grads
    for fast, ref in ((fast_x, ref_x), (fast_y, ref_y)):
        assert (fast is None) == (ref is None)
        if ref is None:
            continue
        assert fast.shape == ref.shape and fast.dtype == dtype and fast.is_contiguous()
        tol = (1e-7 if dtype == torch.float64 else 1e-3) * ref.abs().max().item()
        torch.testing.assert_close(fast, ref, atol=tol, rtol=0)


@pytest.mark.parametrize("shape,fast", [((2, 2, 24, 24), True),  # 2 scales (reduced rule), window 11
                                        ((1, 2, 23, 25), True),  # 2 scales, odd sides: padded pooling
                                        ((1, 2, 9, 9), False)])  # 1 scale, 9-tap window
def test_gradcheck_float64(shape, fast):
    x, y = _pair(shape, noise=0.3, seed=3, dtype=torch.float64)
    # Keep away from the clamp's flat 0/1 so that finite differences see the same function.
    x, y = (0.05 + 0.9 * t for t in (x, y))
    assert torch.autograd.gradcheck(ms_ssim_per_channel, (x.requires_grad_(), y.requires_grad_()), fast_mode=fast)


def test_autocast_does_not_change_the_computation():
    x, y = _pair((1, 2, 40, 40), noise=0.2, seed=9)
    plain = ms_ssim_per_channel(x, y)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        inside = ms_ssim_per_channel(x, y)
    assert inside.dtype == torch.float32 and torch.equal(inside, plain)


def test_shape_mismatch_raises():
    with pytest.raises(ValueError, match="two equal"):
        ms_ssim_per_channel(torch.zeros(1, 2, 16, 16), torch.zeros(1, 2, 16, 17))
