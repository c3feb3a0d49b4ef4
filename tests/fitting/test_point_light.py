"""The one-point-light renderer with written-out gradients against the general renderer (float64)."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from surfacenet_cli.fitting.observations import flash_scenes  # noqa: E402
from surfacenet_cli.rendering.point_light import render_point_light  # noqa: E402
from surfacenet_cli.rendering.render import render, surface_points  # noqa: E402


def _maps(batch: int, h: int, w: int, seed: int) -> torch.Tensor:
    """Random maps whose normals lean far enough that some pixels face away from light or camera."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(batch, 10, h, w, generator=g, dtype=torch.float64)
    x[:, 3:5] = 1.6 * torch.randn(batch, 2, h, w, generator=g, dtype=torch.float64)
    x[:, 5] = 0.05 + x[:, 5]
    x[:, 6] = 0.1 + 0.85 * x[:, 6]
    return x


def _poses(batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    cams = torch.tensor([[0.3, -0.2, 4.0], [1.5, 0.5, 2.0], [-0.5, 0.1, 3.0], [2.5, -2.0, 1.0]],
                        dtype=torch.float64)[:batch]
    return cams, cams + torch.tensor([0.2, -0.1, 0.05], dtype=torch.float64)


@pytest.mark.parametrize("batch,maps_batch,size", [(1, 1, (5, 7)), (3, 1, (6, 6)), (3, 3, (4, 9))])
def test_matches_the_general_renderer(batch, maps_batch, size):
    x = _maps(maps_batch, *size, seed=batch)
    cams, lights = _poses(batch)
    expected = render(x.expand(batch, -1, -1, -1), flash_scenes(cams, lights))
    got = render_point_light(x, cams, lights)
    assert got.dtype == torch.float64
    assert torch.allclose(got, expected, rtol=1e-10, atol=1e-12)


def test_points_place_a_tile_of_a_larger_patch():
    x = _maps(1, 8, 8, seed=5)
    cams, lights = _poses(2)
    full = render_point_light(x, cams, lights)
    pts = surface_points(8, 8, dtype=torch.float64)[:2]
    band = render_point_light(x[:, :, 2:5], cams, lights, pts[:, 2:5])
    assert torch.allclose(band, full[:, :, 2:5], rtol=1e-12, atol=1e-14)
    general = render(x.expand(2, -1, -1, -1)[:, :, 2:5], flash_scenes(cams, lights), pts[:, 2:5])
    assert torch.allclose(general, full[:, :, 2:5], rtol=1e-10, atol=1e-12)


def test_gradients_match_finite_differences_across_branches():
    x = _maps(1, 4, 5, seed=11)
    cams, lights = _poses(3)
    # Several pixels face away from the light (n·l < 0) or have n·h <= 0: the clamped branches are crossed.
    n = x[:, 3:6] / x[:, 3:6].norm(dim=1, keepdim=True)
    nl = (n * (lights[:, :, None, None] - surface_points(4, 5, dtype=torch.float64)[None])).sum(1)
    assert bool((nl < 0).any()) and bool((nl > 0).any())
    x.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: render_point_light(t, cams, lights), (x,), eps=1e-6, atol=1e-6)


def test_gradients_equal_autograd_of_the_general_renderer():
    x = _maps(1, 6, 6, seed=3).requires_grad_(True)
    cams, lights = _poses(4)
    weights = torch.rand(4, 3, 6, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    (render_point_light(x, cams, lights) * weights).sum().backward()
    ours = x.grad.clone()
    x.grad = None
    (render(x.expand(4, -1, -1, -1), flash_scenes(cams, lights)) * weights).sum().backward()
    assert torch.allclose(ours, x.grad, rtol=1e-8, atol=1e-10)


def test_bad_shapes_are_refused():
    cams, lights = _poses(2)
    with pytest.raises(ValueError, match="svbrdf"):
        render_point_light(torch.zeros(1, 9, 4, 4), cams, lights)
    with pytest.raises(ValueError, match="batch"):
        render_point_light(torch.zeros(3, 10, 4, 4), cams, lights)
    with pytest.raises(ValueError, match="points"):
        render_point_light(torch.zeros(1, 10, 4, 4), cams, lights, torch.zeros(2, 3, 4))
