"""Generator and discriminator: shapes, ranges, unit normals, configs, torchvision key layout."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from surfacenet_cli.conventions import CHANNEL_SLICES, MAP_NAMES, MAPS  # noqa: E402
from surfacenet_cli.errors import ModelError  # noqa: E402
from surfacenet_cli.training.networks import (  # noqa: E402
    DISCRIMINATORS,
    GENERATORS,
    build_discriminator,
    build_generator,
    count_flops,
    count_parameters,
)
from surfacenet_cli.training.networks.backbone import ResNet, load_torchvision_weights  # noqa: E402
from surfacenet_cli.training.step import native_bf16  # noqa: E402

SIZES = [(256, 256), (320, 256), (264, 264)]


pytestmark = pytest.mark.usefixtures("one_thread")


def _check_maps(out: torch.Tensor, batch: int, h: int, w: int) -> None:
    assert out.shape == (batch, 10, h, w)
    assert out.dtype == torch.float32
    assert torch.isfinite(out).all()
    for name in MAP_NAMES:
        low, high = MAPS[name].value_range
        values = out[:, CHANNEL_SLICES[name]]
        assert values.min() >= low and values.max() <= high, name
    normal = out[:, CHANNEL_SLICES["normal"]].double()
    assert torch.allclose(normal.norm(dim=1), torch.ones_like(normal[:, 0]), atol=1e-5)
    assert (normal[:, 2] > 0).all()


def _forward(gen, h: int, w: int, batch: int = 1, bf16: bool = False) -> torch.Tensor:
    torch.manual_seed(h * 1000 + w)
    photo = torch.rand(batch, 3, h, w) * 2 - 1
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        return gen(photo)


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_compact_shapes_ranges_unit_normals(size):
    gen = build_generator("compact").eval()
    _check_maps(_forward(gen, *size, batch=2), 2, *size)


@pytest.mark.parametrize("name", ["paper", "resnet50"])
def test_big_configs_small_input(name):
    gen = build_generator(name).eval()
    _check_maps(_forward(gen, 48, 64), 1, 48, 64)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper", "resnet50"])
def test_big_configs_shapes_ranges(name):
    # bf16 autocast keeps this to seconds on a CPU with native bf16 (the heads still run in
    # float32); elsewhere emulated bf16 is many times slower than fp32.
    gen = build_generator(name).eval()
    for size in SIZES:
        _check_maps(_forward(gen, *size, bf16=native_bf16(torch.device("cpu"))), 1, *size)


def test_train_mode_output_and_gradients_reach_every_parameter():
    gen = build_generator("compact").train()
    out = gen(torch.rand(2, 3, 64, 64) * 2 - 1)
    _check_maps(out.detach(), 2, 64, 64)
    (out * torch.randn_like(out)).sum().backward()
    missing = [n for n, p in gen.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing


def test_bf16_autocast_output_is_float32_and_close():
    gen = build_generator("compact").eval()
    ref = _forward(gen, 64, 64)
    out = _forward(gen, 64, 64, bf16=True)
    assert out.dtype == torch.float32
    assert (out - ref).abs().max() < 0.1


def test_output_stride_8_backbone_and_dilations():
    gen = build_generator("paper")
    with torch.no_grad():
        feats = gen.backbone(torch.zeros(1, 3, 256, 256))
    assert feats.shape == (1, 2048, 32, 32)
    # torchvision replace_stride_with_dilation=[False, True, True]: first block keeps the previous rate.
    assert gen.backbone.layer3[0].conv2.dilation == (1, 1) and gen.backbone.layer3[1].conv2.dilation == (2, 2)
    assert gen.backbone.layer4[0].conv2.dilation == (2, 2) and gen.backbone.layer4[2].conv2.dilation == (4, 4)
    assert [c[0].dilation for c in gen.aspp[0].convs[1:4]] == [(12, 12), (24, 24), (36, 36)]


def test_compact_budget():
    gen = build_generator("compact")
    assert count_parameters(gen) <= 8_000_000
    assert count_flops(gen, torch.zeros(1, 3, 256, 256)) <= 40e9


def test_flop_counter_hand_computed():
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3, padding=1), torch.nn.ConvTranspose2d(8, 4, 4, 2, 1))
    # conv: 16·16 outputs × 8 ch × 3·3·3 MACs; transposed: 16·16 inputs × 8 ch × 4·4·4 MACs.
    expected = 2 * (16 * 16 * 8 * 27 + 16 * 16 * 8 * 64)
    assert count_flops(net, torch.zeros(1, 3, 16, 16)) == expected


@pytest.mark.parametrize("variant", [{"decoder": "interpolate"}, {"input_skips": False},
                                     {"decoder": "interpolate", "input_skips": False}])
def test_table3_variants(variant):
    gen = build_generator({"name": "compact", **variant}).eval()
    _check_maps(_forward(gen, 64, 80), 1, 64, 80)
    assert count_parameters(gen) != count_parameters(build_generator("compact"))


def test_config_round_trip_rebuilds_same_architecture():
    gen = build_generator({"name": "compact", "input_skips": False})
    again = build_generator(gen.config)
    assert {k: v.shape for k, v in gen.state_dict().items()} == {k: v.shape for k, v in again.state_dict().items()}
    again.load_state_dict(gen.state_dict())


def test_bad_configs_and_inputs():
    with pytest.raises(ValueError, match="valid generators: .*compact"):
        build_generator("nope")
    with pytest.raises(ValueError, match="unknown generator option"):
        build_generator({"name": "compact", "colour": 1})
    with pytest.raises(ValueError, match="valid decoders"):
        build_generator({"name": "compact", "decoder": "magic"})
    gen = build_generator("compact")
    with pytest.raises(ValueError, match="multiples of 8"):
        gen(torch.zeros(1, 3, 60, 64))
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        gen(torch.zeros(1, 4, 64, 64))


def test_backbone_keys_follow_torchvision():
    # torchvision's resnet50 state_dict has 320 entries, 2 of them fc.*; resnet18: 122 (2 fc).
    r50 = ResNet("bottleneck", (3, 4, 6, 3), (64, 128, 256, 512))
    r18 = ResNet("basic", (2, 2, 2, 2), (64, 128, 256, 512))
    assert len(r50.state_dict()) == 318 and len(r18.state_dict()) == 120
    keys = set(r50.state_dict())
    assert {"conv1.weight", "bn1.running_var", "layer1.0.downsample.0.weight", "layer1.0.downsample.1.bias",
            "layer4.2.conv3.weight", "layer4.2.bn3.num_batches_tracked"} <= keys
    assert r50.state_dict()["layer2.0.downsample.0.weight"].shape == (512, 256, 1, 1)


def test_load_torchvision_weights(tmp_path):
    source = ResNet("basic", (1, 1, 1, 1), (8, 16, 16, 16), stem=8)
    for p in source.parameters():
        torch.nn.init.normal_(p)
    state = {f"module.{k}": v for k, v in source.state_dict().items()}
    state["fc.weight"] = torch.zeros(10, 16)
    path = tmp_path / "weights.pth"
    torch.save({"state_dict": state}, path)
    target = ResNet("basic", (1, 1, 1, 1), (8, 16, 16, 16), stem=8)
    load_torchvision_weights(target, path)
    for k, v in source.state_dict().items():
        assert torch.equal(target.state_dict()[k], v)
    gen = build_generator({"name": "compact", "layers": [1, 1, 1, 1], "widths": [8, 16, 16, 16], "stem": 8,
                           "backbone_weights": str(path)})
    assert torch.equal(gen.backbone.conv1.weight, source.conv1.weight)
    assert gen.config["backbone_weights"] is None

    state["module.conv1.weight"] = torch.zeros(8, 3, 5, 5)
    torch.save(state, tmp_path / "wrong.pth")
    with pytest.raises(ModelError, match="shapes do not match.*conv1.weight"):
        load_torchvision_weights(target, tmp_path / "wrong.pth")
    with pytest.raises(ModelError, match="missing"):
        load_torchvision_weights(ResNet("basic", (1, 2, 1, 1), (8, 16, 16, 16), stem=8), path)
    with pytest.raises(ModelError, match="not found"):
        load_torchvision_weights(target, tmp_path / "absent.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError, match="cannot read"):
        load_torchvision_weights(target, tmp_path / "junk.pth")


@pytest.mark.parametrize("with_image", [False, True])
def test_patch_discriminator_14x14(with_image):
    disc = build_discriminator({"name": "patch", "with_image": with_image, "base": 8})
    convs = [m for m in disc.modules() if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == 6 and convs[0].in_channels == (13 if with_image else 10)
    maps = torch.rand(2, 10, 256, 256)
    image = torch.rand(2, 3, 256, 256) * 2 - 1 if with_image else None
    assert disc(maps, image).shape == (2, 1, 14, 14)
    tall = torch.rand(1, 3, 320, 256) * 2 - 1 if with_image else None
    assert disc(torch.rand(1, 10, 320, 256), tall).shape == (1, 1, 18, 14)


def test_default_patch_discriminator_and_image_discriminator():
    assert build_discriminator(None)(torch.rand(1, 10, 256, 256)).shape == (1, 1, 14, 14)
    disc = build_discriminator({"name": "image", "base": 8, "with_image": True})
    assert disc(torch.rand(3, 10, 256, 256), torch.rand(3, 3, 256, 256)).shape == (3, 1, 1, 1)
    with pytest.raises(ValueError, match="pass the input photo"):
        disc(torch.rand(3, 10, 256, 256))
    with pytest.raises(ValueError, match="valid discriminators: patch, image"):
        build_discriminator("mystery")
    assert set(DISCRIMINATORS) == {"patch", "image"} and set(GENERATORS) >= {"paper", "resnet50", "compact"}


def test_bench_train_step_updates_both_networks(capsys):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_train.py"
    spec = importlib.util.spec_from_file_location("bench_train", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    gen = build_generator({"name": "compact", "layers": [1, 1, 1, 1], "widths": [8, 8, 16, 16], "stem": 8,
                           "aspp_channels": 16, "decoder_channels": [16, 8, 8]})
    disc = build_discriminator({"name": "patch", "base": 8})
    opt_g, opt_d = torch.optim.Adam(gen.parameters(), 1e-3), torch.optim.Adam(disc.parameters(), 1e-3)
    before_g = [p.detach().clone() for p in gen.parameters()]
    before_d = [p.detach().clone() for p in disc.parameters()]
    photo = torch.rand(2, 3, 64, 64) * 2 - 1
    with torch.no_grad():
        target = gen(torch.rand(2, 3, 64, 64) * 2 - 1)
    bench.train_step(gen, disc, opt_g, opt_d, photo, target, photo.flip(0), bf16=True)
    # Not all: the convs feeding a zero-initialised residual BN get no gradient on the first step.
    assert sum(not torch.equal(a, b) for a, b in zip(before_g, gen.parameters(), strict=True)) > len(before_g) // 2
    assert sum(not torch.equal(a, b) for a, b in zip(before_d, disc.parameters(), strict=True)) > len(before_d) // 2
    assert bench.main(["--configs", "compact", "--size", "64", "--batch", "1", "--steps", "1", "--warmup", "0",
                       "--modes", "fp32", "--threads", "1", "--disc-base", "8"]) == 0
    assert "| compact | 2.27 |" in capsys.readouterr().out


# ------------------------------------------------------------------ ASPP image pooling


def test_aspp_without_image_pooling_is_translation_equivariant():
    """Without its pooling branch ASPP's output at a pixel depends only on a window around it, so
    a crop's interior equals the full input's there (the property tiled capture needs); with the
    branch, the crop's own summary shifts every pixel."""
    from surfacenet_cli.training.networks.aspp import ASPP

    torch.manual_seed(0)
    x = torch.randn(1, 8, 48, 48)
    crop = x[..., 8:40, 8:40]
    for pooling in (False, True):
        aspp = ASPP(8, 8, rates=(1, 2, 3), image_pooling=pooling).eval()
        with torch.no_grad():
            full, part = aspp(x)[..., 8:40, 8:40], aspp(crop)
        interior = (full - part)[..., 3:-3, 3:-3].abs().max().item()  # rate 3: 3 px reach
        if pooling:
            assert interior > 1e-3
        else:
            assert interior < 1e-5
            assert len(aspp.convs) == 4 and aspp.project[0].in_channels == 4 * 8


def test_drop_image_pooling_equals_a_zeroed_branch():
    from surfacenet_cli.training.networks.aspp import drop_image_pooling

    torch.manual_seed(1)
    with_pool = build_generator({"name": "compact"}).eval()
    without = build_generator({"name": "compact", "aspp_image_pooling": False}).eval()
    assert count_parameters(without) < count_parameters(with_pool)
    state = drop_image_pooling(with_pool.state_dict(), "aspp.0.", 3)
    without.load_state_dict(state)  # strict: every key and shape fits
    # Reference: the original network whose pooling branch outputs exactly 0 (ReLU of -1e4).
    pool = with_pool.aspp[0].convs[4].conv
    with torch.no_grad():
        pool.weight.zero_()
        pool.bias.fill_(-1e4)
    photo = torch.rand(1, 3, 64, 96) * 2 - 1
    with torch.no_grad():
        assert torch.allclose(without(photo), with_pool(photo), atol=1e-6)
    with pytest.raises(ValueError, match="no image-pooling branch"):
        drop_image_pooling(state, "aspp.0.", 3)


@pytest.mark.parametrize("size", [(5, 7), (8, 8), (8, 9), (12, 5), (16, 16)], ids=str)
def test_atrous_conv_skips_only_taps_that_read_padding(size):
    """AtrousConv2d (rate 8) against nn.Conv2d with the same float64 weights: the same output
    and gradients on maps smaller than, as large as, and larger than the rate."""
    from surfacenet_cli.training.networks.aspp import AtrousConv2d

    torch.manual_seed(3)
    fast = AtrousConv2d(4, 5, 8, bias=True).double()
    plain = torch.nn.Conv2d(4, 5, 3, padding=8, dilation=8, bias=True).double()
    plain.load_state_dict(fast.state_dict())
    x = torch.randn(2, 4, *size, dtype=torch.float64)
    grad_out = torch.randn(2, 5, *size, dtype=torch.float64)
    results = []
    for conv in (fast, plain):
        xi = x.clone().requires_grad_()
        out = conv(xi)
        out.backward(grad_out)
        results.append((out.detach(), xi.grad, conv.weight.grad, conv.bias.grad))
    for a, b in zip(*results, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    outer = results[0][2].clone()
    outer[..., 1, 1] = 0
    # The outer taps learn only where they can reach the map.
    assert (float(outer.abs().max()) == 0) == (max(size) <= 8)


def test_compact_aspp_branches_are_atrous_convs_with_the_state_dict_names_of_before():
    from surfacenet_cli.training.networks.aspp import AtrousConv2d

    gen = build_generator({"name": "compact", "aspp_image_pooling": False})
    atrous = [name for name, m in gen.named_modules() if isinstance(m, AtrousConv2d)]
    assert atrous == ["aspp.0.convs.1.0", "aspp.0.convs.2.0", "aspp.0.convs.3.0"]
    assert [gen.get_submodule(n).dilation[0] for n in atrous] == [12, 24, 36]
    assert {f"{n}.weight" for n in atrous} <= set(gen.state_dict())


def test_zero_unreached_taps_changes_nothing_at_the_training_size():
    """At 24×24 features (192² crops) the rate-24 and rate-36 branches' outer taps only read
    padding: zeroing them leaves the output bit-identical there, changes it on a larger input,
    and keeps the rate-12 branch whole."""
    from surfacenet_cli.training.checkpoint import with_unreached_taps_zeroed
    from surfacenet_cli.training.networks.aspp import zero_unreached_taps

    torch.manual_seed(2)
    gen = build_generator({"name": "compact", "aspp_image_pooling": False}).eval()
    state, changed = zero_unreached_taps(gen.state_dict(), "aspp.0.", (12, 24, 36), 24)
    assert changed == [24, 36]
    zeroed = build_generator({"name": "compact", "aspp_image_pooling": False}).eval()
    zeroed.load_state_dict(state)
    for i in (2, 3):
        w = state[f"aspp.0.convs.{i}.0.weight"]
        outer = w.clone()
        outer[..., 1, 1] = 0
        assert w[..., 1, 1].abs().sum() > 0 and float(outer.abs().max()) == 0
    torch.testing.assert_close(state["aspp.0.convs.1.0.weight"], gen.state_dict()["aspp.0.convs.1.0.weight"])
    with torch.no_grad():
        small = torch.rand(1, 3, 192, 192) * 2 - 1
        assert torch.equal(zeroed(small), gen(small))
        large = torch.rand(1, 3, 384, 384) * 2 - 1
        assert (zeroed(large) - gen(large)).abs().max() > 1e-5
    # The checkpoint form reads the crop from the run config: 256² crops reach rate 24.
    ckpt = {"generator": gen.state_dict(), "generator_config": dict(gen.config), "optimizers": [1],
            "config": {"crop_size": 256}}
    out, changed = with_unreached_taps_zeroed(ckpt)
    assert changed == [36] and out["optimizers"] is None


# ------------------------------------------------------------------ encoder skips

COMPACT_NP = {"name": "compact", "aspp_image_pooling": False}
TINY_NP = {"name": "compact", "layers": [1, 1, 1, 1], "widths": [8, 8, 16, 16], "stem": 8, "aspp_channels": 16,
           "aspp_rates": [1, 2, 3], "decoder_channels": [16, 8, 8], "aspp_image_pooling": False}


def _randomise_bn(gen) -> None:
    # Non-trivial BN affine and statistics, so that no path is accidentally constant.
    with torch.no_grad():
        for module in gen.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                module.weight.uniform_(0.5, 1.5)
                module.bias.uniform_(-0.2, 0.2)
                module.running_mean.uniform_(-0.2, 0.2)
                module.running_var.uniform_(0.5, 2.0)


def _wake_skips(gen, scale: float = 0.2) -> None:
    """Random weights on the decoder inputs that read the encoder skips (zero at construction)."""
    params = dict(gen.named_parameters())
    with torch.no_grad():
        for key, old in gen.grown_inputs.items():
            params[key][old:].normal_(0.0, scale)


def test_encoder_skips_start_as_the_generator_without_them():
    from surfacenet_cli.training.networks import expand_state_dict

    torch.manual_seed(5)
    old = build_generator(COMPACT_NP)
    _randomise_bn(old)
    new = build_generator({**COMPACT_NP, "encoder_skips": True})
    state = expand_state_dict(old.state_dict(), new)
    new.load_state_dict(state)  # strict: every key and shape fits
    assert set(state) - set(old.state_dict()) == {k for k in state if k.startswith("encoder_proj.")} != set()
    for key, width in new.grown_inputs.items():
        assert torch.equal(state[key][:width], old.state_dict()[key])
        assert float(state[key][width:].abs().max()) == 0.0
    for size in ((64, 96), (128, 128)):
        photo = torch.rand(2, 3, *size) * 2 - 1
        with torch.no_grad():
            torch.testing.assert_close(new.eval()(photo), old.eval()(photo), atol=1e-5, rtol=0)
            # Training mode: BN over the batch; the skips' own BN statistics still feed zero weights.
            torch.testing.assert_close(new.train()(photo), old.train()(photo), atol=1e-5, rtol=0)
    # The skip path is live: waking its weights changes the output.
    _wake_skips(new)
    with torch.no_grad():
        photo = torch.rand(1, 3, 64, 64) * 2 - 1
        assert (new.eval()(photo) - old.eval()(photo)).abs().max() > 1e-3


def test_encoder_skips_built_from_the_same_seed_leave_the_rest_unchanged():
    """Same seed, with and without skips: every other weight is identical (so a fresh run is the
    same function at step 0) and the global RNG ends in the same state (so the discriminator built
    next is identical too: a paired comparison differs only by the skips)."""
    torch.manual_seed(11)
    plain = build_generator(TINY_NP).state_dict()
    after_plain = torch.rand(4)
    torch.manual_seed(11)
    gen = build_generator({**TINY_NP, "encoder_skips": True})
    assert torch.equal(torch.rand(4), after_plain)
    state = gen.state_dict()
    for key, value in plain.items():
        width = gen.grown_inputs.get(key)
        assert torch.equal(state[key] if width is None else state[key][:width], value), key
    for key, width in gen.grown_inputs.items():
        assert float(state[key][width:].abs().max()) == 0.0
    assert gen.decoder[1].up.in_channels == state["decoder.1.up.weight"].shape[0] == 16 + 3 + 16
    # The projections are random (not zero) and depend on the seed.
    torch.manual_seed(12)
    other = build_generator({**TINY_NP, "encoder_skips": True}).state_dict()
    assert state["encoder_proj.0.0.weight"].abs().min() > 0
    assert not torch.equal(other["encoder_proj.0.0.weight"], state["encoder_proj.0.0.weight"])


def test_expand_state_dict_refuses_other_differences():
    from surfacenet_cli.training.networks import expand_state_dict

    new = build_generator({**TINY_NP, "encoder_skips": True})
    other = build_generator({**TINY_NP, "aspp_channels": 24})
    with pytest.raises(ValueError, match=r"aspp\..*does not fit"):
        expand_state_dict(other.state_dict(), new)
    wider = build_generator({**TINY_NP, "decoder_channels": [16, 12, 8]})
    with pytest.raises(ValueError, match=r"decoder\.1\.up\.weight: shape \(19, 12, 4, 4\), expected \(19, 8, 4, 4\)"):
        expand_state_dict(wider.state_dict(), new)
    with pytest.raises(ValueError, match="missing keys"):
        expand_state_dict({k: v for k, v in build_generator(TINY_NP).state_dict().items() if "heads" not in k}, new)
    with pytest.raises(ValueError, match="no encoder skips"):
        expand_state_dict(other.state_dict(), build_generator(TINY_NP))
    with pytest.raises(ValueError, match="encoder_skips needs decoder 'learned'"):
        build_generator({"name": "compact", "decoder": "interpolate", "encoder_skips": True})


def test_encoder_skip_gradients_reach_the_new_weights():
    """Step 0: the zero decoder inputs get gradients (the skips' features are not zero); the
    projections get none yet (they feed zero weights). One SGD step later they do."""
    torch.manual_seed(6)
    gen = build_generator({**COMPACT_NP, "encoder_skips": True}).train()
    params = dict(gen.named_parameters())
    photo = torch.rand(2, 3, 64, 64) * 2 - 1
    target = torch.randn(2, 10, 64, 64)
    (gen(photo) * target).sum().backward()
    for key, old in gen.grown_inputs.items():
        assert params[key].grad[old:].abs().max() > 0, key
    assert all(float(p.grad.abs().max()) == 0.0 for n, p in params.items() if n.startswith("encoder_proj."))
    with torch.no_grad():
        for p in gen.parameters():
            p -= 1e-2 * p.grad
    gen.zero_grad()
    (gen(photo) * target).sum().backward()
    for name in ("encoder_proj.0.0.weight", "encoder_proj.1.0.weight"):
        assert params[name].grad.abs().max() > 0, name


def test_encoder_skips_cost_matches_a_hand_count():
    plain = build_generator(COMPACT_NP)
    gen = build_generator({**COMPACT_NP, "encoder_skips": True})
    c, layer1, stem = 16, 32, 32  # encoder_skip_channels, layer1 and stem widths of compact
    out1, out2 = 32, 16  # decoder stages 1 (H/4 -> H/2) and 2 (H/2 -> H) output widths
    # Two 1x1 convs (no bias) + BN (weight, bias); c more input channels of two 4x4 transposed convs.
    assert count_parameters(gen) - count_parameters(plain) == (layer1 * c + 2 * c) + (stem * c + 2 * c) \
        + c * out1 * 16 + c * out2 * 16
    h = w = 256
    quarter, half = (h // 4) * (w // 4), (h // 2) * (w // 2)
    macs = quarter * c * layer1 + half * c * stem + quarter * c * 16 * out1 + half * c * 16 * out2
    x = torch.zeros(1, 3, h, w)
    assert count_flops(gen, x) - count_flops(plain, x) == 2 * macs


@pytest.mark.parametrize("axis", [2, 3])
def test_encoder_skips_keep_translation_equivariance(axis):
    """Shifted by a multiple of 8 (the output stride), a crop's maps equal the full input's where
    the crop's border is out of reach: what overlapping capture tiles need. The reach of this tiny
    generator is ~153 px, so the crop is a long strip cut along one axis (the other axis keeps the
    same borders); a shift of 4 breaks it, which shows the check can fail."""
    torch.manual_seed(7)
    gen = build_generator({**TINY_NP, "encoder_skips": True}).eval()
    _randomise_bn(gen)
    _wake_skips(gen)
    shape = [1, 3, 32, 32]
    shape[axis] = 512
    photo = torch.rand(*shape) * 2 - 1
    gaps = {}
    for offset in (48, 44):
        with torch.no_grad():
            full = gen(photo).narrow(axis, offset, 384)
            part = gen(photo.narrow(axis, offset, 384))
        gaps[offset] = float((full - part).narrow(axis, 160, 64).abs().max())
    assert gaps[48] < 1e-5
    assert gaps[44] > 1e-4


def _wake_light(gen, scale: float = 0.3) -> None:
    """Random weights on the inputs that read the light channels (zero at construction)."""
    params = dict(gen.named_parameters())
    with torch.no_grad():
        for key, (dim, start) in gen.light_inputs.items():
            params[key].narrow(dim, start, gen.light_channels).normal_(0.0, scale)


@pytest.mark.parametrize("skips", [False, True])
def test_light_channels_start_as_the_generator_without_them(skips):
    """From a 3-channel generator's weights (with or without encoder skips), a generator with
    light channels computes the same maps whatever the light channels hold, in eval and training
    mode; a 3-channel input is "light unknown" (zeros)."""
    from surfacenet_cli.training.networks import expand_state_dict, with_light

    torch.manual_seed(7)
    old = build_generator({**COMPACT_NP, "encoder_skips": skips})
    _randomise_bn(old)
    new = build_generator({**COMPACT_NP, "encoder_skips": skips, "light_channels": 3})
    assert new.backbone.conv1.weight.shape[1] == 6
    assert set(new.light_inputs) == {"backbone.conv1.weight", "decoder.0.up.weight", "decoder.1.up.weight",
                                     "decoder.2.up.weight"}
    state = expand_state_dict(old.state_dict(), new)
    new.load_state_dict(state)
    photo = torch.rand(2, 3, 64, 96) * 2 - 1
    light = torch.randn(2, 3, 64, 96)
    with torch.no_grad():
        for mode in (new.eval, new.train):
            mode()
            old.train(new.training)
            torch.testing.assert_close(new(with_light(photo, light, 3)), old(photo), atol=1e-5, rtol=0)
        new.eval()
        torch.testing.assert_close(new(photo), new(with_light(photo, None, 3)), atol=0, rtol=0)
    # The light path is live once its weights move, and reads the channels.
    _wake_light(new)
    with torch.no_grad():
        a = new(with_light(photo, light, 3))
        b = new(with_light(photo, -light, 3))
    assert (a - b).abs().max() > 1e-3
    # A light generator's own weights expand to themselves.
    again = expand_state_dict(new.state_dict(), new)
    assert all(torch.equal(again[k], v) for k, v in new.state_dict().items())


def test_light_channels_expand_a_skips_state_into_both():
    """Encoder skips trained, light channels added: each segment of the widened decoder inputs
    keeps its values (skip rows included), the light rows are zero."""
    from surfacenet_cli.training.networks import expand_state_dict

    torch.manual_seed(8)
    old = build_generator({**TINY_NP, "encoder_skips": True})
    _wake_skips(old)
    new = build_generator({**TINY_NP, "encoder_skips": True, "light_channels": 3})
    state = expand_state_dict(old.state_dict(), new)
    for key in ("decoder.1.up.weight", "decoder.2.up.weight"):
        start = new.light_inputs[key][1]
        assert torch.equal(state[key][:start], old.state_dict()[key])
        assert float(state[key][start:].abs().max()) == 0.0
    plain = build_generator({**TINY_NP, "light_channels": 3})
    with pytest.raises(ValueError, match="unexpected keys"):
        expand_state_dict(old.state_dict(), plain)
    with pytest.raises(ValueError, match="light_channels must be 0 or 3"):
        build_generator({**TINY_NP, "light_channels": 2})
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\) or \(B, 6, H, W\)"):
        plain(torch.zeros(1, 4, 32, 32))


def test_light_channel_gradients_reach_the_new_weights():
    torch.manual_seed(9)
    gen = build_generator({**TINY_NP, "light_channels": 3}).train()
    params = dict(gen.named_parameters())
    x = torch.cat([torch.rand(2, 3, 32, 32) * 2 - 1, torch.randn(2, 3, 32, 32)], 1)
    (gen(x) * torch.randn(2, 10, 32, 32)).sum().backward()
    for key, (dim, start) in gen.light_inputs.items():
        assert params[key].grad.narrow(dim, start, 3).abs().max() > 0, key
