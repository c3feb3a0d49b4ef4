"""Export: dynamic-shape ONNX parity with PyTorch, metadata contract, int8, capture of the file."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")

from click.testing import CliRunner  # noqa: E402

from surfacenet_cli.cli import main  # noqa: E402
from surfacenet_cli.contract import METADATA_KEY, parse_contract  # noqa: E402
from surfacenet_cli.errors import InputError, ModelError  # noqa: E402
from surfacenet_cli.training import export as export_module  # noqa: E402
from surfacenet_cli.training.export import (  # noqa: E402
    PARITY_RULE,
    ParityRule,
    default_overlap,
    export_onnx,
    trained_tile,
)
from surfacenet_cli.training.networks import build_generator, count_parameters  # noqa: E402

TINY = {"name": "compact", "layers": [1, 1, 1, 1], "widths": [8, 8, 16, 16], "stem": 8, "aspp_channels": 16,
        "decoder_channels": [16, 8, 8]}
SHAPES = ((2, 64, 64), (1, 48, 80))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(3)
    gen = build_generator(TINY)
    # Non-trivial BN statistics and weights, so that the eval-mode graph is not near-constant.
    with torch.no_grad():
        for module in gen.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                module.running_mean.uniform_(-0.2, 0.2)
                module.running_var.uniform_(0.5, 2.0)
                module.weight.uniform_(0.5, 1.5)
    ckpt = {"generator": gen.state_dict(), "generator_config": gen.config, "step": 42,
            "config": {"data": {"sources": [{"type": "procedural", "weight": 1.0}]}},
            "data": {"sources": ["procedural x1.0"]},
            "metrics": {"rmse/diffuse": 0.05, "per_scene": torch.tensor([0.1, 0.2])}}
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    torch.save(ckpt, path)
    return path, gen.eval()


def _meta(path) -> dict:
    model = onnx.load(str(path))
    return {p.key: p.value for p in model.metadata_props}


def _session(path):
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])


@pytest.fixture(scope="module")
def exported(checkpoint, tmp_path_factory):
    path = tmp_path_factory.mktemp("onnx") / "tiny.onnx"
    report = export_onnx(checkpoint[0], path, verify_shapes=SHAPES, name="tiny", threads=1)
    return path, report


def test_parity_reported_at_two_sizes(exported):
    path, report = exported
    assert set(report.parity) == {"2x64x64", "1x48x80"}
    for values in report.parity.values():
        assert PARITY_RULE.accepts(values)
        assert values["onnx_vs_pytorch_max"] <= values["onnx_max"] + values["pytorch_max"]  # triangle inequality
        # This model is well conditioned: the limits stay at a few float32 steps of the maps.
        assert values["rms_limit"] < 1e-6 and values["max_limit"] < 2e-5
    recorded = parse_contract(_meta(path)[METADATA_KEY]).extras["export"]
    assert {k: pytest.approx(v) for k, v in report.parity.items()} == recorded["parity"]
    assert recorded["parity_rule"] == PARITY_RULE.describe() and "float64" in recorded["parity_rule"]


def test_graph_is_dynamic_and_matches_pytorch_at_an_unseen_size(exported, checkpoint):
    path, _ = exported
    session = _session(path)
    inp = session.get_inputs()[0]
    assert inp.name == "image" and [isinstance(d, int) for d in inp.shape] == [False, True, False, False]
    model = onnx.load(str(path))
    assert {o.domain: o.version for o in model.opset_import}[""] == 17
    photo = np.random.default_rng(1).uniform(-1, 1, (3, 3, 40, 96)).astype(np.float32)
    (out,) = session.run(["maps"], {"image": photo})
    with torch.no_grad():
        ref = checkpoint[1](torch.from_numpy(photo)).numpy()
    assert out.shape == (3, 10, 40, 96)
    assert np.abs(out - ref).max() <= 1e-4
    assert out.std() > 1e-3  # a graph that ignores its input would pass parity trivially otherwise


def test_metadata_contract_and_extras(exported, checkpoint):
    path, report = exported
    contract = parse_contract(_meta(path)[METADATA_KEY])
    assert contract.name == "tiny" and contract.version.endswith("+step42")
    assert contract.input.encoding == "srgb" and contract.input.range == (-1.0, 1.0)
    assert contract.input.multiple_of == 8 and contract.output_name == "maps"
    assert (contract.maps["normal"].start, contract.maps["normal"].stop) == (3, 6)
    assert (contract.tile_size, contract.tile_overlap) == (256, 64)
    model = contract.extras["model"]
    assert model["parameters"] == count_parameters(checkpoint[1]) == report.parameters
    assert count_parameters(build_generator(model["config"])) == model["parameters"]
    assert model["gflops_per_256px"] > 0
    assert contract.extras["map_encodings"]["diffuse"]["integer_file_encoding"] == "srgb"
    assert contract.extras["training"]["data"] == {"sources": ["procedural x1.0"]}
    assert contract.extras["metrics"] == {"rmse/diffuse": 0.05, "per_scene": [pytest.approx(0.1), pytest.approx(0.2)]}
    assert contract.extras["export"]["quantization"] is None
    json.dumps(contract.extras)


def test_exported_file_runs_in_capture(exported, tmp_path):
    from surfacenet_cli.io import read_map, write_map
    from surfacenet_cli.session import load_generator

    path, _ = exported
    gen = load_generator(path)
    assert gen.contract.name == "tiny"
    photo = np.random.default_rng(2).uniform(0.05, 0.9, (72, 88, 3)).astype(np.float32)
    write_map(tmp_path / "photo.png", "diffuse", photo, fmt="png")
    result = CliRunner().invoke(main, ["capture", str(tmp_path / "photo.png"), "-o", str(tmp_path / "out"),
                                       "--model", str(path), "--tile", "64", "--overlap", "16", "--threads", "1"])
    assert result.exit_code == 0, result.output
    normal = read_map(tmp_path / "out" / "photo_normal.png", "normal")
    assert normal.shape == (72, 88, 3)
    assert np.allclose(np.linalg.norm(normal, axis=-1), 1.0, atol=0.02)
    for name in ("diffuse", "roughness", "specular"):
        assert (tmp_path / "out" / f"photo_{name}.png").is_file()


def test_int8_export_runs_and_keeps_metadata(checkpoint, exported, tmp_path):
    path = tmp_path / "tiny-int8.onnx"
    report = export_onnx(checkpoint[0], path, quantize="int8", calibration="random", calibration_count=4, calibration_size=64,
                         verify_shapes=SHAPES, threads=1)
    ops = {node.op_type for node in onnx.load(str(path)).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    contract = parse_contract(_meta(path)[METADATA_KEY])
    assert "int8" in contract.extras["export"]["quantization"]["type"]
    assert set(report.quantized) == {"2x64x64", "1x48x80"}
    for values in report.quantized.values():
        assert 0 < values["max_abs_diff"] < 0.5 and values["mean_abs_diff"] < 0.05
    photo = np.random.default_rng(3).uniform(-1, 1, (1, 3, 56, 40)).astype(np.float32)
    (out,) = _session(path).run(["maps"], {"image": photo})
    assert out.shape == (1, 10, 56, 40) and np.isfinite(out).all()
    assert path.stat().st_size < exported[0].stat().st_size


def test_parity_failure_writes_nothing(checkpoint, tmp_path):
    target = tmp_path / "model.onnx"
    target.write_bytes(b"previous model")
    with pytest.raises(ModelError, match="differs from PyTorch.*nothing written"):
        export_onnx(checkpoint[0], target, verify_shapes=SHAPES[1:], parity_rule=ParityRule(0, 0, 0, 0), threads=1)
    assert target.read_bytes() == b"previous model"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx"]


def test_bad_checkpoints(checkpoint, tmp_path):
    state = torch.load(checkpoint[0], weights_only=False)
    state["generator_config"] = {**state["generator_config"], "stem": 16}
    torch.save(state, tmp_path / "mismatch.pt")
    with pytest.raises(ModelError, match="do not fit its config"):
        export_onnx(tmp_path / "mismatch.pt", tmp_path / "a.onnx")
    with pytest.raises(ModelError, match="not found"):
        export_onnx(tmp_path / "absent.pt", tmp_path / "a.onnx")
    with pytest.raises(ValueError, match="opset 17 is too low for the dynamo"):
        export_onnx(checkpoint[0], tmp_path / "a.onnx", exporter="dynamo")
    assert not (tmp_path / "a.onnx").exists()


def test_cli_export_and_errors(checkpoint, tmp_path):
    runner = CliRunner()
    out = tmp_path / "cli.onnx"
    result = runner.invoke(main, ["export", str(checkpoint[0]), "-o", str(out), "--name", "cli-model",
                                  "--model-version", "9.9", "--tile-size", "128", "--tile-overlap", "32", "-q",
                                  "--threads", "1", "--tile-level"])
    assert result.exit_code == 0, result.output
    assert "fp32 parity" in result.output and "tiles 128/32 levelled" in result.output
    contract = parse_contract(_meta(out)[METADATA_KEY])
    assert (contract.name, contract.version, contract.tile_size, contract.tile_overlap) == ("cli-model", "9.9", 128, 32)
    assert contract.tile_level
    (tmp_path / "junk.pt").write_bytes(b"junk")
    result = runner.invoke(main, ["export", str(tmp_path / "junk.pt"), "-o", str(tmp_path / "x.onnx")])
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "junk.pt" in lines[0] and "Traceback" not in result.output
    result = runner.invoke(main, ["export", str(checkpoint[0]), "-o", str(tmp_path / "x.onnx"), "--tile-size", "100"])
    assert result.exit_code == 2 and "multiple of 8" in result.output


SCHEDULE = [{"until": 0.7, "sizes": [96, 128]}, {"until": 0.95, "sizes": [128, 192]},
            {"until": 1.0, "sizes": [192, 256]}]


def test_the_advised_tile_is_the_largest_crop_trained_at():
    def ckpt(step, **config):
        return {"step": step, "config": config}

    run = {"crop_size": 256, "steps": 100, "crop_schedule": SCHEDULE}
    # Steps 0..69 are in the first phase (t < 0.7); step index 70 is the first of the second.
    assert trained_tile(ckpt(1, **run)) == (128, 32)
    assert trained_tile(ckpt(70, **run)) == (128, 32)
    assert trained_tile(ckpt(71, **run)) == (192, 64)
    assert trained_tile(ckpt(95, **run)) == (192, 64)
    assert trained_tile(ckpt(96, **run)) == (256, 64)
    assert trained_tile(ckpt(100, **run)) == (256, 64)
    assert trained_tile(ckpt(10, crop_size=192)) == (192, 64)  # no curriculum: the crop
    assert trained_tile({"step": 3}) == (256, 64)  # a config that says neither
    assert [default_overlap(s) for s in (64, 96, 128, 136, 256)] == [16, 24, 32, 64, 64]


def test_export_advises_the_trained_tile_unless_told(checkpoint, tmp_path):
    ckpt = torch.load(checkpoint[0], weights_only=False)
    ckpt["config"] = {**ckpt["config"], "crop_size": 256, "steps": 100, "crop_schedule": SCHEDULE}  # step 42
    report = export_onnx(ckpt, tmp_path / "a.onnx", verify_shapes=SHAPES[:1], threads=1)
    assert (report.contract.tile_size, report.contract.tile_overlap) == (128, 32)
    report = export_onnx(ckpt, tmp_path / "b.onnx", verify_shapes=SHAPES[:1], threads=1, tile_size=192)
    assert (report.contract.tile_size, report.contract.tile_overlap) == (192, 64)
    with pytest.raises(InputError, match="overlap under half"):
        export_onnx(ckpt, tmp_path / "c.onnx", verify_shapes=SHAPES[:1], threads=1, tile_overlap=64)
    assert not (tmp_path / "c.onnx").exists()


@pytest.mark.slow
def test_dynamo_exporter(checkpoint, tmp_path):
    report = export_onnx(checkpoint[0], tmp_path / "d.onnx", exporter="dynamo", opset=18, verify_shapes=SHAPES,
                         threads=1)
    assert all(PARITY_RULE.accepts(v) for v in report.parity.values())
    assert parse_contract(_meta(tmp_path / "d.onnx")[METADATA_KEY]).extras["export"]["exporter"] == "dynamo"


@pytest.mark.slow
def test_compact_default_export_size(tmp_path):
    gen = build_generator("compact")
    ckpt = {"generator": gen.state_dict(), "generator_config": gen.config, "step": 0}
    report = export_onnx(ckpt, tmp_path / "compact.onnx", verify_shapes=((1, 64, 64), (1, 48, 72)), threads=1)
    assert report.size_bytes <= 32 * 2**20


def test_generator_without_image_pooling_exports_with_parity(tmp_path):
    torch.manual_seed(4)
    gen = build_generator({**TINY, "aspp_image_pooling": False})
    path = tmp_path / "np.pt"
    torch.save({"generator": gen.state_dict(), "generator_config": gen.config, "step": 1, "config": {}}, path)
    report = export_onnx(path, tmp_path / "np.onnx", verify_shapes=SHAPES, name="np", threads=1)
    assert all(PARITY_RULE.accepts(v) for v in report.parity.values())
    out = _session(tmp_path / "np.onnx").run(None, {"image": np.zeros((1, 3, 64, 64), np.float32)})[0]
    assert out.shape == (1, 10, 64, 64)


def test_encoder_skips_export_with_parity_and_stay_shift_equivariant(tmp_path):
    """A generator with encoder skips (their weights woken up, so the path matters) exports with
    parity at two sizes, and the ONNX graph keeps the shift-by-8 equivariance tiled capture needs:
    a strip cropped at a multiple of 8 gives the full input's maps beyond the reach of its border
    (this tiny generator's reach is ~153 px)."""
    torch.manual_seed(9)
    gen = build_generator({**TINY, "aspp_rates": [1, 2, 3], "aspp_image_pooling": False, "encoder_skips": True})
    params = dict(gen.named_parameters())
    with torch.no_grad():
        for key, old in gen.grown_inputs.items():
            params[key][old:].normal_(0.0, 0.2)
    path = tmp_path / "enc.pt"
    torch.save({"generator": gen.state_dict(), "generator_config": gen.config, "step": 1, "config": {}}, path)
    report = export_onnx(path, tmp_path / "enc.onnx", verify_shapes=SHAPES, name="enc", threads=1)
    assert all(PARITY_RULE.accepts(v) for v in report.parity.values())
    assert report.parameters == count_parameters(gen)
    contract = parse_contract(_meta(tmp_path / "enc.onnx")[METADATA_KEY])
    assert contract.extras["model"]["config"]["encoder_skips"] is True
    assert "encoder-feature skips" in contract.extras["model"]["architecture"]
    session = _session(tmp_path / "enc.onnx")
    photo = np.random.default_rng(3).uniform(-1, 1, (1, 3, 32, 512)).astype(np.float32)
    (full,) = session.run(["maps"], {"image": photo})
    (part,) = session.run(["maps"], {"image": np.ascontiguousarray(photo[..., 48:432])})
    assert np.abs(full[..., 48 + 160:48 + 224] - part[..., 160:224]).max() < 1e-5
    # The skips are in the graph: with their decoder weights zeroed again the maps change.
    gen.eval()
    with torch.no_grad():
        for key, old in gen.grown_inputs.items():
            params[key][old:].zero_()
        assert np.abs(full - gen(torch.from_numpy(photo)).numpy()).max() > 1e-3


# ------------------------------------------------------------------------------ the parity rule
#
# Float32 rounding differs between CPUs' kernels (onnxruntime's, oneDNN's for AVX2, AVX-512 or
# AMX) and a model amplifies it where it is ill conditioned: the 6-step `compact-cpu` model's
# normals reach max|float32 − float64| ~3e-4, so a fixed 1e-4 between onnxruntime and PyTorch
# refused a correct graph (issue 29, item 6). The rule compares both against float64 instead.


def _noise(rng, shape, sigma):
    return rng.normal(0.0, sigma, shape)


def test_parity_rule_values_are_the_rms_and_max_of_each_error():
    ref = np.zeros((1, 2, 1, 2))
    fp32 = np.array([3e-6, -4e-6, 0.0, 0.0]).reshape(ref.shape)
    onnx_out = np.array([0.0, 0.0, 1e-6, -1e-6]).reshape(ref.shape)
    values = ParityRule(rms_factor=2.0, rms_floor=1e-7, max_factor=3.0, max_floor=1e-6).measure(onnx_out, fp32, ref)
    assert values["pytorch_rms"] == pytest.approx(np.sqrt((9 + 16) / 4) * 1e-6)  # 2.5e-6
    assert values["pytorch_max"] == pytest.approx(4e-6)
    assert values["onnx_rms"] == pytest.approx(np.sqrt(2 / 4) * 1e-6)
    assert values["onnx_max"] == pytest.approx(1e-6)
    assert values["onnx_vs_pytorch_max"] == pytest.approx(4e-6)
    assert values["rms_limit"] == pytest.approx(2.0 * 2.5e-6 + 1e-7)
    assert values["max_limit"] == pytest.approx(3.0 * 4e-6 + 1e-6)


@pytest.mark.parametrize("amplification", [1e-3, 1.0, 1e3])
def test_parity_rule_is_invariant_to_how_much_the_model_amplifies_rounding(amplification):
    """Independent float32-like noise of similar size passes and 8x the noise fails, whatever the
    noise's scale (without floors, the rule only sees ratios)."""
    rng = np.random.default_rng(5)
    rule = ParityRule(rms_floor=0.0, max_floor=0.0)
    shape, sigma = (2, 10, 64, 64), 1e-7 * amplification
    ref = rng.uniform(0.0, 1.0, shape)
    fp32 = ref + _noise(rng, shape, sigma)
    for ratio in (0.5, 1.0, 2.0):
        assert rule.accepts(rule.measure(ref + _noise(rng, shape, ratio * sigma), fp32, ref))
    assert not rule.accepts(rule.measure(ref + _noise(rng, shape, 8 * sigma), fp32, ref))


def test_parity_rule_catches_a_local_error_and_non_finite_values():
    rng = np.random.default_rng(6)
    shape = (1, 10, 64, 64)
    ref = rng.uniform(0.0, 1.0, shape)
    fp32 = ref + _noise(rng, shape, 1e-6)
    good = ref + _noise(rng, shape, 1e-6)
    assert PARITY_RULE.accepts(PARITY_RULE.measure(good, fp32, ref))
    spiked = good.copy()
    spiked[0, 4, 10, 10] += 20 * np.abs(fp32 - ref).max()  # one wrong value: the RMS hardly moves
    values = PARITY_RULE.measure(spiked, fp32, ref)
    assert values["onnx_rms"] <= values["rms_limit"] and not PARITY_RULE.accepts(values)
    nan = good.copy()
    nan[0, 0, 0, 0] = np.nan
    assert not PARITY_RULE.accepts(PARITY_RULE.measure(nan, fp32, ref))
    assert not PARITY_RULE.accepts(PARITY_RULE.measure(good, nan, ref))  # PyTorch's own NaN never passes


def test_parity_floor_is_about_one_float32_step():
    """Where float32 PyTorch happens to be exact, one float32 step at 1.0 on every value still
    passes (and eight on a few); 1e-6 on every value does not."""
    ref = np.linspace(0.0, 1.0, 4096, dtype=np.float32).astype(np.float64)
    step = 2.0**-23  # np.spacing(np.float32(1.0))
    last_bit = ref + step * np.where(np.arange(4096) % 2, 1.0, -1.0)
    assert PARITY_RULE.accepts(PARITY_RULE.measure(last_bit, ref, ref))
    few = ref.copy()
    few[::512] += 8 * step
    assert PARITY_RULE.accepts(PARITY_RULE.measure(few, ref, ref))
    assert not PARITY_RULE.accepts(PARITY_RULE.measure(ref + 1e-6, ref, ref))


# ------------------------------------------------------------------------------ models that must export

def _trained(tmp_path_factory, name: str, **changes):
    from surfacenet_cli.training import config as tc
    from surfacenet_cli.training.trainer import Trainer

    cfg = tc.merge(tc.preset("tiny-test"), {"steps": 6, **changes})
    run = tmp_path_factory.mktemp(name)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        Trainer(cfg, run).run()
    finally:
        torch.set_num_threads(threads)
    return run / "last.pt"


#: `compact-cpu`'s traits on the tiny generator: light channels, no image pooling, a weight
#: average (after 6 steps nearly the initial weights) with re-estimated BatchNorm statistics —
#: the recipe of the model that failed to export, and the worst conditioned of these.
RECIPE = {"generator": {"light_channels": 3, "aspp_image_pooling": False}, "ema_decay": 0.999, "ema_bn_batches": 6}


@pytest.fixture(scope="module")
def six_steps(tmp_path_factory):
    return _trained(tmp_path_factory, "six", **RECIPE)


def _fresh_checkpoint(**changes) -> dict:
    torch.manual_seed(11)
    gen = build_generator({**TINY, **changes})  # BatchNorm statistics as initialised: mean 0, var 1
    return {"generator": gen.state_dict(), "generator_config": gen.config, "step": 0, "config": {}}


@pytest.mark.parametrize("changes", [{}, RECIPE["generator"]], ids=["tiny", "light-channels"])
def test_a_freshly_initialised_model_exports(changes, tmp_path):
    report = export_onnx(_fresh_checkpoint(**changes), tmp_path / "fresh.onnx", verify_shapes=SHAPES, threads=1)
    assert set(report.parity) == {"2x64x64", "1x48x80"} and (tmp_path / "fresh.onnx").is_file()
    assert all(PARITY_RULE.accepts(v) for v in report.parity.values())


def test_a_six_step_model_exports(six_steps, tmp_path):
    report = export_onnx(six_steps, tmp_path / "six.onnx", verify_shapes=SHAPES, threads=1)
    assert all(PARITY_RULE.accepts(v) for v in report.parity.values())
    # Its float32 rounding is amplified well above a trained model's (the fixture's < 1e-7).
    assert max(v["pytorch_rms"] for v in report.parity.values()) > 1e-7


@pytest.mark.slow
def test_a_six_step_bf16_model_exports_against_a_float32_reference(tmp_path_factory, tmp_path):
    """A run under bf16 autocast (emulated on CPUs without native bf16) keeps float32 weights;
    export, even called inside a bf16 autocast, traces and checks in float32/float64."""
    ckpt = _trained(tmp_path_factory, "bf16", precision="bf16", **RECIPE)
    assert torch.load(ckpt, weights_only=False)["config"]["precision"] == "bf16"
    before = torch.backends.mkldnn.conv.fp32_precision
    with torch.autocast("cpu", dtype=torch.bfloat16):
        report = export_onnx(ckpt, tmp_path / "bf16.onnx", verify_shapes=SHAPES, threads=1)
        assert torch.is_autocast_enabled("cpu")
    assert torch.backends.mkldnn.conv.fp32_precision == before
    for values in report.parity.values():
        assert PARITY_RULE.accepts(values)
        assert values["pytorch_rms"] < 1e-5  # a bf16 PyTorch side would be ~1e-3 off float64
    graph = onnx.load(str(tmp_path / "bf16.onnx")).graph
    casts = [a.i for n in graph.node if n.op_type == "Cast" for a in n.attribute if a.name == "to"]
    assert onnx.TensorProto.BFLOAT16 not in casts
    assert all(i.data_type == onnx.TensorProto.FLOAT for i in graph.initializer if i.data_type != onnx.TensorProto.INT64)


def test_a_checkpoint_with_bf16_weights_exports(tmp_path):
    ckpt = _fresh_checkpoint()
    ckpt["generator"] = {k: v.to(torch.bfloat16) if v.is_floating_point() else v for k, v in ckpt["generator"].items()}
    ckpt["config"] = {"precision": "bf16"}
    report = export_onnx(ckpt, tmp_path / "w.onnx", verify_shapes=SHAPES[1:], threads=1)
    assert all(PARITY_RULE.accepts(v) for v in report.parity.values())


_ISA_SCRIPT = """
import json, sys, torch
from surfacenet_cli.training.export import export_onnx
torch.set_num_threads(1)
report = export_onnx(sys.argv[1], sys.argv[2], verify_shapes={shapes!r}, threads=1)
print(json.dumps({{"capability": torch.backends.cpu.get_cpu_capability(), "parity": report.parity}}))
"""


@pytest.mark.filterwarnings("ignore:TF32 acceleration on top of oneDNN")
def test_the_check_passes_across_the_kernels_this_cpu_offers(six_steps, tmp_path):
    """PyTorch on other kernels (oneDNN without its blocked layouts, oneDNN capped at SSE4.1 with
    ATen's scalar kernels) rounds differently, as another CPU would: the export passes under each."""
    default = export_onnx(six_steps, tmp_path / "a.onnx", verify_shapes=SHAPES, threads=1).parity
    with torch.backends.mkldnn.flags(enabled=False):
        plain = export_onnx(six_steps, tmp_path / "b.onnx", verify_shapes=SHAPES, threads=1).parity
    env = {**os.environ, "ONEDNN_MAX_CPU_ISA": "SSE41", "ATEN_CPU_CAPABILITY": "default", "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", _ISA_SCRIPT.format(shapes=SHAPES), str(six_steps),
                           str(tmp_path / "c.onnx")], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["capability"] == "DEFAULT"
    for key in default:
        for other in (plain, result["parity"]):
            assert PARITY_RULE.accepts(other[key])
            assert other[key]["pytorch_max"] != default[key]["pytorch_max"]  # other kernels really ran


# ------------------------------------------------------------------------------ wrong graphs are refused

def _scale(factor: float):
    return lambda a: a * np.float32(factor)


def _swap_first_two(a):
    a = a.copy()
    a[[0, 1]] = a[[1, 0]]
    return a


#: Realistic export bugs: (ONNX node, its input index, change). Node names are the legacy
#: exporter's module paths.
CORRUPTIONS = {
    "a weight 1 % off": [("/decoder.1/res/res.0/conv1/Conv", 1, _scale(1.01))],
    "two channels swapped": [("/decoder.2/res/res.0/conv2/Conv", 1, _swap_first_two)],
    "a dropped bias": [("/roughness/Conv", 2, np.zeros_like)],
}


def _corrupting_export(edits):
    from onnx import numpy_helper

    original = export_module._export_graph

    def export_graph(gen, path, **kwargs):
        original(gen, path, **kwargs)
        model = onnx.load(str(path))
        inits = {i.name: i for i in model.graph.initializer}
        nodes = {n.name: n for n in model.graph.node}
        for node, index, change in edits:
            init = inits[nodes[node].input[index]]
            init.CopyFrom(numpy_helper.from_array(change(numpy_helper.to_array(init)).astype(np.float32), init.name))
        onnx.save(model, str(path))

    return export_graph


@pytest.mark.parametrize("bug", sorted(CORRUPTIONS))
@pytest.mark.parametrize("model", ["fresh", "six steps"])
def test_a_corrupted_graph_is_refused_and_nothing_written(bug, model, six_steps, tmp_path, monkeypatch):
    source = _fresh_checkpoint() if model == "fresh" else six_steps
    target = tmp_path / "model.onnx"
    target.write_bytes(b"previous model")
    monkeypatch.setattr(export_module, "_export_graph", _corrupting_export(CORRUPTIONS[bug]))
    with pytest.raises(ModelError) as info:
        export_onnx(source, target, verify_shapes=SHAPES, threads=1)
    message = str(info.value)
    assert "differs from PyTorch by more than float32 rounding" in message and message.endswith("nothing written")
    assert "\n" not in message and "2x64x64: rms" in message
    assert target.read_bytes() == b"previous model"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx"]


def test_a_graph_onnxruntime_cannot_load_is_a_one_line_error(checkpoint, tmp_path, monkeypatch):
    def broken(gen, path, **kwargs):
        path.write_bytes(b"not an onnx file")

    monkeypatch.setattr(export_module, "_export_graph", broken)
    with pytest.raises(ModelError, match="onnxruntime cannot load the exported graph.*nothing written") as info:
        export_onnx(checkpoint[0], tmp_path / "m.onnx", verify_shapes=SHAPES[1:], threads=1)
    assert "\n" not in str(info.value)
    assert list(tmp_path.iterdir()) == []
