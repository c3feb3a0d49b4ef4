"""The light-offset channels on the training side agree with capture's definition."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from surfacenet_cli.light import FlashEstimate, light_channels  # noqa: E402
from surfacenet_cli.rendering import scenes  # noqa: E402
from surfacenet_cli.training.seeding import step_generator  # noqa: E402
from surfacenet_cli.training.stream import _render_inputs  # noqa: E402


def _maps(b: int, size: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    maps = torch.rand(b, 10, size, size, generator=g)
    n = torch.cat([(torch.rand(b, 2, size, size, generator=g) - 0.5) * 0.6, torch.ones(b, 1, size, size)], 1)
    maps[:, 3:6] = n / n.norm(dim=1, keepdim=True)
    return maps


def test_training_channels_equal_captures_for_the_same_flash():
    """A flash at a known place over a W-pixel crop (crop units): the channels are capture's for
    the same flash converted to pixels (foot x = (L_x + 1) W / 2, y = (1 - L_y) H / 2, height
    L_z W / 2), including a tiled placement whose flash is far outside the crop."""
    photo = scenes.flash_scene(3, camera_xy=torch.tensor([[0.0, 0.0], [0.4, -0.3], [0.0, 0.0]]),
                               light_offset=torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.05, -1.0], [0.0, 0.0, 0.0]]),
                               disc_points=7)
    tile = scenes.place_scene(photo, torch.tensor([1.0, 1.0, 6.0]), torch.tensor([[0, 0], [0, 0], [4.5, -3.0]]))
    size = 24
    got = scenes.light_offset_channels(tile, size, size)
    pos = scenes.flash_position(tile).double()
    for b in range(3):
        lx, ly, lz = (float(v) for v in pos[b])
        flash = FlashEstimate(x=(lx + 1) * size / 2, y=(1 - ly) * size / 2, height=lz * size / 2, confidence=1.0)
        want = light_channels(size, size, flash, dtype=np.float64).transpose(2, 0, 1)
        np.testing.assert_allclose(got[b].numpy(), want, atol=1e-5)
    # The disc's centre is where its points are on average: the camera plus the offset.
    torch.testing.assert_close(scenes.flash_position(photo)[1], torch.tensor([0.5, -0.25, photo.camera[1, 2] - 1.0]))
    # Unknown items are zeros; noise moves the channels as documented (zero noise: no change).
    known = torch.tensor([True, False, True])
    masked = scenes.light_offset_channels(tile, size, size, known=known)
    assert float(masked[1].abs().max()) == 0.0 and torch.equal(masked[0], got[0])
    g = torch.Generator().manual_seed(3)
    noisy = scenes.light_offset_channels(tile, size, size, generator=g, position_std=0.1, height_std=0.2)
    assert not torch.allclose(noisy[:, :2], got[:, :2]) and torch.equal(noisy[:, 2], got[:, 2])
    # Position noise alone shifts each item's channels by one constant (in heights) everywhere.
    g = torch.Generator().manual_seed(3)
    moved = scenes.light_offset_channels(tile, size, size, generator=g, position_std=0.1)
    shift = (moved - got)[:, :2].flatten(2)
    torch.testing.assert_close(shift, shift[..., :1].expand_as(shift), atol=1e-5, rtol=0)
    assert float(shift.abs().min()) > 0


def test_batches_carry_light_for_flash_items_and_zeros_otherwise():
    maps = _maps(8, 32, seed=1)
    options = {"natural_fraction": 0.5}
    light = {"unknown_share": 0.0, "position_std": 0.0, "height_std": 0.0}
    g = step_generator(0, 3, 0, "scene")
    image, lights = _render_inputs(maps, g, options, {**light, "generator": torch.Generator().manual_seed(1)})
    # The photos are those drawn without light channels.
    plain, none = _render_inputs(maps, step_generator(0, 3, 0, "scene"), options)
    assert none is None and torch.equal(image, plain)
    flag = lights[:, 2].flatten(1)
    assert set(flag.min(1).values.tolist()) <= {0.0, 1.0} and torch.equal(flag.min(1).values, flag.max(1).values)
    natural = flag[:, 0] == 0
    assert 0 < int(natural.sum()) < 8
    assert float(lights[natural].abs().max()) == 0.0
    # Flash items: the channels fall by 2 / (W L_z) per pixel to the right: a plane in x and y.
    flash = lights[~natural]
    dx = flash[:, 0, :, 1:] - flash[:, 0, :, :-1]
    dy = flash[:, 1, 1:, :] - flash[:, 1, :-1, :]
    torch.testing.assert_close(dx, dx[:, :1, :1].expand_as(dx))
    torch.testing.assert_close(dy, dy[:, :1, :1].expand_as(dy))
    assert bool((dx < 0).all()) and bool((dy > 0).all())
    # Every flash item unknown: all zeros.
    _, unknown = _render_inputs(maps, step_generator(0, 3, 0, "scene"), options,
                                {**light, "unknown_share": 1.0, "generator": torch.Generator().manual_seed(1)})
    assert float(unknown.abs().max()) == 0.0
