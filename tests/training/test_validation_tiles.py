"""Validation run the way capture runs a model: tiled at the tile a run has trained at."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from surfacenet_cli.conventions import CHANNEL_SLICES, MAPS, TOTAL_CHANNELS
from surfacenet_cli.errors import InputError
from surfacenet_cli.training import config as tc
from surfacenet_cli.training.validation import predict_maps, validation_tiles

pytestmark = pytest.mark.usefixtures("one_thread")
CPU = torch.device("cpu")


class PointwiseGenerator(nn.Module):
    """A 1x1 convolution: purely local, so tiling must not change its maps anywhere."""

    def __init__(self, light_channels: int = 0) -> None:
        super().__init__()
        self.light_channels = light_channels
        self.conv = nn.Conv2d(3 + light_channels, TOTAL_CHANNELS, 1)
        torch.manual_seed(3)
        nn.init.uniform_(self.conv.weight, -1.5, 1.5)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


def reference_maps(gen: PointwiseGenerator, images: np.ndarray, light: np.ndarray | None) -> np.ndarray:
    """float64 1x1 convolution of ``images`` ``(N, 3, H, W)`` in [0, 1], clipped to each map's range,
    normals unit length: what capture's blended, finished maps of a local network are."""
    x = images.astype(np.float64) * 2.0 - 1.0
    if gen.light_channels:
        x = np.concatenate([x, light.astype(np.float64)], axis=1)
    w = gen.conv.weight.detach().double().numpy()[:, :, 0, 0]
    b = gen.conv.bias.detach().double().numpy()
    out = np.einsum("oc,nchw->nohw", w, x) + b[None, :, None, None]
    for name, spec in MAPS.items():
        sl = CHANNEL_SLICES[name]
        out[:, sl] = np.clip(out[:, sl], *spec.value_range)
    n = out[:, CHANNEL_SLICES["normal"]]
    out[:, CHANNEL_SLICES["normal"]] = n / np.linalg.norm(n, axis=1, keepdims=True)
    return out


@pytest.mark.parametrize("light_channels", [0, 3])
def test_tiled_prediction_of_a_local_network_equals_the_whole_image_everywhere(light_channels):
    rng = np.random.default_rng(0)
    images = rng.uniform(0, 1, (2, 3, 72, 56)).astype(np.float32)
    light = rng.normal(0, 1, (2, 3, 72, 56)).astype(np.float32) if light_channels else None
    gen = PointwiseGenerator(light_channels)
    expected = reference_maps(gen, images, light)
    pred = predict_maps(gen, torch.from_numpy(images), None if light is None else torch.from_numpy(light),
                        device=CPU, precision="fp32", batch_size=3, tile=32, overlap=8)
    assert pred.shape == (2, TOTAL_CHANNELS, 72, 56) and pred.dtype == torch.float32
    assert np.abs(pred.numpy() - expected).max() < 1e-5


def test_tiled_prediction_with_light_unknown_gives_the_network_zeros():
    images = np.random.default_rng(1).uniform(0, 1, (1, 3, 40, 40)).astype(np.float32)
    gen = PointwiseGenerator(3)
    pred = predict_maps(gen, torch.from_numpy(images), None, device=CPU, precision="fp32", tile=24, overlap=4)
    assert np.abs(pred.numpy() - reference_maps(gen, images, np.zeros((1, 3, 40, 40)))).max() < 1e-5


def test_tiled_validation_matches_capture_of_the_exported_model(tmp_path):
    """A real (non-local) generator: validation's tiled maps are capture's maps of its ONNX export."""
    from surfacenet_cli.capture import estimate_maps
    from surfacenet_cli.colorspace import srgb_to_linear
    from surfacenet_cli.session import load_generator
    from surfacenet_cli.training.checkpoint import save_checkpoint
    from surfacenet_cli.training.export import export_onnx
    from surfacenet_cli.training.networks import build_generator

    torch.manual_seed(5)
    gen = build_generator(tc.preset("tiny-test")["generator"]).eval()
    save_checkpoint({"generator": gen.state_dict(), "generator_config": gen.config, "step": 1}, tmp_path / "g.pt")
    export_onnx(tmp_path / "g.pt", tmp_path / "g.onnx", tile_size=48, tile_overlap=16)
    photo = np.random.default_rng(2).uniform(0.05, 0.95, (80, 104, 3)).astype(np.float32)
    maps, grid = estimate_maps(load_generator(tmp_path / "g.onnx"), srgb_to_linear(photo).astype(np.float32),
                               tile=48, overlap=16)
    assert grid.count > 4
    pred = predict_maps(gen, torch.from_numpy(photo.transpose(2, 0, 1).copy())[None], None, device=CPU,
                        precision="fp32", tile=48, overlap=16)[0].numpy()
    for name, values in maps.items():
        assert np.abs(pred[CHANNEL_SLICES[name]].transpose(1, 2, 0) - values).max() < 2e-3, name


def test_whole_image_prediction_is_the_plain_forward():
    images = torch.rand(3, 3, 32, 32)
    gen = PointwiseGenerator()
    with torch.no_grad():
        plain = gen(images * 2 - 1)
    assert torch.allclose(predict_maps(gen, images, None, device=CPU, precision="fp32", batch_size=2), plain)


def test_trained_tile_follows_the_crop_curriculum_and_the_export_overlap():
    cfg = tc.preset("compact-cpu")  # 84 k steps: 96/128 to 0.7, 128/192 to 0.95, then 192/256
    assert cfg["steps"] == 84_000 and cfg["validation"]["tile"] == "trained"
    assert validation_tiles(cfg, 0) == (128, 32)
    assert validation_tiles(cfg, 58_800) == (128, 32)
    assert validation_tiles(cfg, 58_801) == (192, 64)
    assert validation_tiles(cfg, 79_800) == (192, 64)
    assert validation_tiles(cfg, 79_801) == (256, 64)
    assert validation_tiles(tc.merge(cfg, {"validation": {"overlap": 16}}), 58_801) == (192, 16)
    assert validation_tiles(tc.preset("paper"), 10) == (0, 0)
    assert validation_tiles(tc.merge(tc.preset("paper"), {"validation": {"tile": 64}}), 10) == (64, 16)
    assert validation_tiles({"validation": {}}, 5) == (0, 0)  # a config from before validation.tile


@pytest.mark.parametrize("change", [{"tile": 100}, {"tile": -8}, {"tile": "largest"}, {"tile": 64, "overlap": 32},
                                    {"tile": 64, "overlap": 1.5}])
def test_bad_validation_tiles_are_config_errors(change):
    with pytest.raises(InputError, match="validation.(tile|overlap)"):
        tc.validate(tc.merge(tc.preset("tiny-test"), {"validation": change}))
