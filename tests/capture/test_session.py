"""The onnxruntime session: model resolution, contract validation, pre- and postprocessing."""

from __future__ import annotations

import hashlib
import re

import numpy as np
import pytest
from onnx_models import (
    blur_generator,
    contract_json,
    conv_generator,
    local_generator,
    shifted_contract_json,
    wrong_channels_generator,
)

from surfacenet_cli import session as session_module
from surfacenet_cli.contract import parse_contract
from surfacenet_cli.conventions import MAP_NAMES
from surfacenet_cli.errors import ModelError
from surfacenet_cli.session import (
    MODEL_ENV_VAR,
    finish_maps,
    load_generator,
    output_affine,
    resolve_model_path,
)


def test_loads_a_valid_model(tmp_path):
    path = local_generator(tmp_path / "local.onnx")
    generator = load_generator(path, threads=1)
    assert generator.contract.input.name == "image"
    assert generator.contract.tile_size == 64
    assert generator.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    out = generator.infer(np.zeros((2, 3, 5, 7), np.float32))
    assert out.shape == (2, 10, 5, 7)


def _weights(out_channels=10):
    return np.ones((out_channels, 3, 1, 1), np.float32) * 0.1, np.zeros(out_channels, np.float32)


@pytest.mark.parametrize(
    "build, message",
    [
        (lambda p: conv_generator(p, *_weights(), metadata=None), "no 'surfacenet' metadata"),
        (lambda p: conv_generator(p, *_weights(), metadata="{not json"), "not valid JSON"),
        (lambda p: conv_generator(p, *_weights(), input_name="input", metadata=contract_json()),
         "input is named 'input' but its metadata says 'image'"),
        (lambda p: conv_generator(p, *_weights(), input_rank=3), "rank 4"),
        (lambda p: conv_generator(p, *_weights(), fixed_size=(64, 64)), "fixed size"),
        (lambda p: conv_generator(p, *_weights(), output_name="out", metadata=contract_json()),
         "no output 'maps'"),
        (wrong_channels_generator, "has 8 channels, its metadata needs 10"),
    ],
)
def test_rejects_models_that_contradict_the_contract(tmp_path, build, message):
    path = build(tmp_path / "bad.onnx")
    with pytest.raises(ModelError, match=message) as info:
        load_generator(path)
    assert str(path) in str(info.value)


def test_missing_folder_and_corrupt_files(tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        load_generator(tmp_path / "nope.onnx")
    with pytest.raises(ModelError, match="folder"):
        load_generator(tmp_path)
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(b"\x08\x07garbage" * 50)
    with pytest.raises(ModelError, match="not a loadable ONNX model"):
        load_generator(corrupt)
    truncated = tmp_path / "truncated.onnx"
    truncated.write_bytes(local_generator(tmp_path / "ok.onnx").read_bytes()[:60])
    with pytest.raises(ModelError, match=str(truncated)):
        load_generator(truncated)


def test_model_resolution_order(tmp_path, monkeypatch):
    explicit = local_generator(tmp_path / "a.onnx")
    env = local_generator(tmp_path / "b.onnx")
    default = tmp_path / "models" / "surfacenet-compact.onnx"
    monkeypatch.setattr(session_module, "default_model_path", lambda: default)
    monkeypatch.setenv(MODEL_ENV_VAR, str(env))
    assert resolve_model_path(explicit) == (explicit, "--model")
    assert resolve_model_path(None) == (env, MODEL_ENV_VAR)
    monkeypatch.delenv(MODEL_ENV_VAR)
    with pytest.raises(ModelError, match="default model is not installed"):
        resolve_model_path(None)
    default.parent.mkdir()
    default.write_bytes(explicit.read_bytes())
    assert resolve_model_path(None) == (default, "default model")
    monkeypatch.setenv(MODEL_ENV_VAR, str(tmp_path / "gone.onnx"))
    with pytest.raises(ModelError, match=f"does not exist \\(from {MODEL_ENV_VAR}\\)"):
        resolve_model_path(None)


def test_default_model_path_is_the_repository_models_folder():
    # Run from a checkout (no wheel-built copy inside the package): the committed models/ copy.
    path = session_module.default_model_path()
    assert path.name == "surfacenet-compact.onnx"
    assert (path.parent.parent / "surfacenet_cli" / "session.py").is_file()


def test_default_model_prefers_the_copy_installed_in_the_package(tmp_path, monkeypatch):
    # A fake layout: root/surfacenet_cli/session.py, the installed copy in root/surfacenet_cli/models/,
    # the checkout copy in root/models/.
    package = tmp_path / "surfacenet_cli"
    package.mkdir()
    monkeypatch.setattr(session_module, "__file__", str(package / "session.py"))
    installed = package / "models" / "surfacenet-compact.onnx"
    checkout = tmp_path / "models" / "surfacenet-compact.onnx"
    assert session_module.default_model_candidates() == (installed, checkout)
    monkeypatch.delenv(MODEL_ENV_VAR, raising=False)
    with pytest.raises(ModelError, match=f"^{re.escape(str(installed))}: the default model is not installed"):
        resolve_model_path(None)  # neither: the installed location is named
    checkout.parent.mkdir()
    local_generator(checkout)
    assert resolve_model_path(None) == (checkout, "default model")
    installed.parent.mkdir()
    local_generator(installed)
    assert resolve_model_path(None) == (installed, "default model")
    checkout.unlink()
    assert resolve_model_path(None) == (installed, "default model")


def _srgb64(x):
    x = np.asarray(x, np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0), 1 / 2.4) - 0.055)


@pytest.mark.parametrize("encoding, value_range", [("srgb", (-1.0, 1.0)), ("linear", (0.0, 1.0)),
                                                   ("srgb", (0.0, 255.0))])
def test_preprocess_follows_the_contract(tmp_path, encoding, value_range):
    import json

    doc = json.loads(contract_json(encoding=encoding))
    doc["input"]["range"] = list(value_range)
    generator = load_generator(blur_generator(tmp_path / "m.onnx", metadata=json.dumps(doc)))
    linear = np.random.default_rng(0).uniform(-0.2, 1.3, size=(9, 11, 3)).astype(np.float32)
    got = generator.preprocess(linear.copy())
    clipped = np.clip(linear.astype(np.float64), 0, 1)
    encoded = _srgb64(clipped) if encoding == "srgb" else clipped
    lo, hi = value_range
    np.testing.assert_allclose(got, lo + (hi - lo) * encoded, rtol=1e-6, atol=1e-5 * (hi - lo))


def test_output_affine_selects_channels_and_maps_ranges():
    contract = parse_contract(shifted_contract_json())  # specular first ... diffuse last, all in [0, 1]
    channels, scale, offset = output_affine(contract, ("diffuse", "normal"))
    assert channels.tolist() == [7, 8, 9, 4, 5, 6]
    raw = np.array([0.0, 0.25, 1.0, 0.0, 0.5, 1.0], np.float32)
    # diffuse [0, 1] -> [0, 1]; normal [0, 1] -> [-1, 1]
    np.testing.assert_allclose(raw * scale + offset, [0.0, 0.25, 1.0, -1.0, 0.0, 1.0], atol=1e-7)


def test_finish_maps_clips_and_renormalises():
    rng = np.random.default_rng(5)
    stack = rng.uniform(-2, 2, size=(6, 5, 10)).astype(np.float32)
    stack[0, 0, 3:6] = 0.0  # a degenerate normal
    expected = stack.astype(np.float64).copy()
    maps = finish_maps(stack, MAP_NAMES)
    assert list(maps) == list(MAP_NAMES)
    np.testing.assert_allclose(maps["diffuse"], np.clip(expected[..., 0:3], 0, 1), atol=1e-7)
    np.testing.assert_allclose(maps["roughness"], np.clip(expected[..., 6:7], 0, 1), atol=1e-7)
    np.testing.assert_allclose(maps["specular"], np.clip(expected[..., 7:10], 0, 1), atol=1e-7)
    n = np.clip(expected[..., 3:6], -1, 1)
    with np.errstate(invalid="ignore"):
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
    n[0, 0] = (0, 0, 1)
    np.testing.assert_allclose(maps["normal"], n, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(maps["normal"], axis=-1), 1.0, atol=1e-6)


def test_finish_maps_subset_layout():
    stack = np.zeros((2, 2, 4), np.float32)
    stack[..., 0] = 0.7  # roughness
    stack[..., 1:] = 0.02  # specular
    maps = finish_maps(stack, ("roughness", "specular"))
    assert set(maps) == {"roughness", "specular"}
    assert maps["roughness"].shape == (2, 2, 1) and np.all(maps["roughness"] == np.float32(0.7))
