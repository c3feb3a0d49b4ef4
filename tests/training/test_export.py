"""Export: dynamic-shape ONNX parity with PyTorch, metadata contract, int8, capture of the file."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")

from click.testing import CliRunner  # noqa: E402

from surfacenet_cli.cli import main  # noqa: E402
from surfacenet_cli.contract import METADATA_KEY, parse_contract  # noqa: E402
from surfacenet_cli.errors import InputError, ModelError  # noqa: E402
from surfacenet_cli.training.export import default_overlap, export_onnx, trained_tile  # noqa: E402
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
    _, report = exported
    assert set(report.parity) == {"2x64x64", "1x48x80"}
    assert all(v <= 1e-4 for v in report.parity.values())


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
        export_onnx(checkpoint[0], target, verify_shapes=SHAPES[1:], tolerance=0.0, threads=1)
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
                                  "--threads", "1"])
    assert result.exit_code == 0, result.output
    assert "fp32 parity" in result.output
    contract = parse_contract(_meta(out)[METADATA_KEY])
    assert (contract.name, contract.version, contract.tile_size, contract.tile_overlap) == ("cli-model", "9.9", 128, 32)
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
    assert all(v <= 1e-4 for v in report.parity.values())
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
    assert max(report.parity.values()) < 1e-4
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
    assert max(report.parity.values()) < 1e-4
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
