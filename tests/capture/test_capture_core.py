"""The capture core below the CLI: estimate_maps and onnxruntime failures at run time."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper
from onnx_models import IR_VERSION, OPSET, contract_json, local_generator, local_reference

from surfacenet_cli.capture import derive_maps, estimate_maps
from surfacenet_cli.contract import METADATA_KEY
from surfacenet_cli.errors import ModelError
from surfacenet_cli.session import load_generator


def _srgb(x):
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0), 1 / 2.4) - 0.055)


def test_estimate_maps_subset_matches_the_reference(tmp_path):
    generator = load_generator(local_generator(tmp_path / "m.onnx"), threads=1)
    linear = np.random.default_rng(2).uniform(0, 1, size=(45, 70, 3)).astype(np.float32)
    expected = local_reference(_srgb(linear.astype(np.float64)) * 2 - 1)
    maps, grid = estimate_maps(generator, linear.copy(), maps=("roughness", "normal"), tile=32, overlap=8)
    assert list(maps) == ["normal", "roughness"] and grid.count > 1
    np.testing.assert_allclose(maps["roughness"], expected[..., 6:7], atol=1e-4)
    normal = expected[..., 3:6] * 2 - 1
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    np.testing.assert_allclose(maps["normal"], normal, atol=1e-4)


def test_estimate_maps_refuses_derived_maps(tmp_path):
    generator = load_generator(local_generator(tmp_path / "m.onnx"), threads=1)
    with pytest.raises(ValueError, match="derive_maps"):
        estimate_maps(generator, np.zeros((32, 32, 3), np.float32), maps=("normal", "height"))


def test_derive_maps_passes_model_maps_through_and_bands_the_conversion():
    rng = np.random.default_rng(3)
    rows = 600  # over two conversion bands of 256 rows
    model_maps = {"diffuse": rng.uniform(0, 1, (rows, 5, 3)).astype(np.float32),
                  "specular": rng.uniform(0, 1, (rows, 5, 3)).astype(np.float32),
                  "roughness": rng.uniform(0, 1, (rows, 5, 1)).astype(np.float32)}
    maps, extra = derive_maps(model_maps, ("orm", "roughness", "basecolor"))
    assert list(maps) == ["roughness", "basecolor", "orm"] and list(extra) == ["orm"]
    assert maps["roughness"] is model_maps["roughness"]
    from surfacenet_cli.pbr import diffuse_specular_to_metal_rough

    base, metal = diffuse_specular_to_metal_rough(model_maps["diffuse"], model_maps["specular"])  # in one go
    np.testing.assert_array_equal(maps["basecolor"], base)
    np.testing.assert_array_equal(maps["orm"][..., 2:], metal)
    np.testing.assert_array_equal(maps["orm"][..., 1:2], model_maps["roughness"])


def test_runtime_failure_of_the_model_is_a_model_error(tmp_path):
    # Valid at load time (symbolic H, W) but reshapes to a fixed 16x16: fails on other tile sizes.
    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, "H", "W"])
    y = helper.make_tensor_value_info("maps", TensorProto.FLOAT, ["N", 10, "H", "W"])
    weight = numpy_helper.from_array(np.ones((10, 3, 1, 1), np.float32) * 0.1, "W")
    shape = numpy_helper.from_array(np.array([-1, 10, 16, 16], np.int64), "shape")
    nodes = [helper.make_node("Conv", ["image", "W"], ["c"]), helper.make_node("Reshape", ["c", "shape"], ["maps"])]
    model = helper.make_model(helper.make_graph(nodes, "g", [x], [y], initializer=[weight, shape]),
                              opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = IR_VERSION
    helper.set_model_props(model, {METADATA_KEY: contract_json()})
    path = tmp_path / "fixed.onnx"
    onnx.save(model, str(path))
    generator = load_generator(path)
    with pytest.raises(ModelError, match="inference failed") as info:
        estimate_maps(generator, np.zeros((40, 40, 3), np.float32), tile=24, overlap=0)
    assert str(path) in str(info.value)
