"""Tiny fixed-weight ONNX generators for the capture tests, built with ``onnx.helper``.

Every model here is a real network whose output the tests can compute independently in numpy
(float64): a per-pixel one (1x1 convolution + sigmoid), box blurs with a k x k receptive field,
and deliberately broken ones (wrong input name or rank, too few output channels, no metadata,
fixed spatial size). They carry the ``surfacenet`` metadata of :mod:`surfacenet_cli.contract`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from surfacenet_cli.contract import METADATA_KEY, default_contract
from surfacenet_cli.conventions import CHANNEL_SLICES, MAP_NAMES

OPSET = 17
IR_VERSION = 8

#: Weights of the per-pixel model: maps = sigmoid(LOCAL_W @ image + LOCAL_B), image in [-1, 1].
LOCAL_W = np.random.default_rng(7).uniform(-1.5, 1.5, size=(10, 3)).astype(np.float32)
LOCAL_B = np.random.default_rng(8).uniform(-0.5, 0.5, size=10).astype(np.float32)


def contract_json(*, map_range: tuple[float, float] | None = None, input_name: str = "image",
                  output_name: str = "maps", encoding: str = "srgb", multiple_of: int = 1,
                  tile: int = 64, overlap: int = 16, light: str | None = None, level: bool = False) -> str:
    """Metadata JSON; ``map_range`` overrides every map's output range (e.g. (0, 1) after a sigmoid);
    ``light``: the light-channel encoding of the input (6 channels), or None (3); ``level``: the
    tile advice's levelling."""
    contract = default_contract(name="test-model", version="1", input_name=input_name, output_name=output_name,
                                tile_size=tile, tile_overlap=overlap, light=light, tile_level=level)
    doc = json.loads(contract.to_json())
    doc["input"]["encoding"] = encoding
    doc["input"]["multiple_of"] = multiple_of
    if map_range is not None:
        for name in MAP_NAMES:
            doc["output"]["maps"][name]["range"] = list(map_range)
    return json.dumps(doc)


def _save(path: Path, nodes, inputs, outputs, initializers, metadata: str | None) -> Path:
    graph = helper.make_graph(nodes, "surfacenet_test", inputs, outputs, initializer=initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="tests")
    model.ir_version = IR_VERSION
    if metadata is not None:
        helper.set_model_props(model, {METADATA_KEY: metadata})
    onnx.checker.check_model(model)
    path = Path(path)
    onnx.save(model, str(path))
    return path


def conv_generator(path: Path, weight: np.ndarray, bias: np.ndarray, *, activation: str | None = None,
                   metadata: str | None = "default", input_name: str = "image", output_name: str = "maps",
                   fixed_size: tuple[int, int] | None = None, input_rank: int = 4) -> Path:
    """A one-convolution generator: ``(N, 3, H, W) -> (N, C, H, W)`` with 'same' zero padding.

    Args:
        weight: ``(C, C_in, k, k)`` float32, k odd (``C_in`` 3, or 6 with light channels).
        bias: ``(C,)``.
        activation: ``None`` or an ONNX unary op name (``"Sigmoid"``, ``"Tanh"``).
        metadata: the contract JSON; ``"default"`` = :func:`contract_json` with matching names; ``None`` = none.
        fixed_size: give the input a fixed ``(H, W)`` instead of symbolic dimensions.
        input_rank: 3 makes a (broken) ``(3, H, W)`` input that is unsqueezed inside the graph.
    """
    k = weight.shape[-1]
    h, w = fixed_size if fixed_size else ("H", "W")
    c_in = weight.shape[1]
    in_shape = ["N", c_in, h, w] if input_rank == 4 else [c_in, h, w]
    x = helper.make_tensor_value_info(input_name, TensorProto.FLOAT, in_shape)
    y = helper.make_tensor_value_info(output_name, TensorProto.FLOAT, ["N", weight.shape[0], h, w])
    inits = [numpy_helper.from_array(weight.astype(np.float32), "W"), numpy_helper.from_array(bias.astype(np.float32), "B")]
    nodes = []
    conv_in = input_name
    if input_rank == 3:
        inits.append(numpy_helper.from_array(np.array([0], np.int64), "axes"))
        nodes.append(helper.make_node("Unsqueeze", [input_name, "axes"], ["x4"]))
        conv_in = "x4"
    conv_out = output_name if activation is None else "pre"
    nodes.append(helper.make_node("Conv", [conv_in, "W", "B"], [conv_out], kernel_shape=[k, k], pads=[k // 2] * 4))
    if activation is not None:
        nodes.append(helper.make_node(activation, ["pre"], [output_name]))
    if metadata == "default":
        metadata = contract_json(input_name=input_name, output_name=output_name)
    return _save(path, nodes, [x], [y], inits, metadata)


def local_generator(path: Path, **kwargs) -> Path:
    """Per-pixel generator: ``sigmoid(LOCAL_W @ x + LOCAL_B)``, every map's range declared as [0, 1]."""
    kwargs.setdefault("metadata", contract_json(map_range=(0.0, 1.0)))
    return conv_generator(path, LOCAL_W[:, :, None, None], LOCAL_B, activation="Sigmoid", **kwargs)


#: Weight of the tile mean in :func:`tile_mean_generator`.
TILE_MEAN_W = np.random.default_rng(9).uniform(-3.0, 3.0, size=(10, 3)).astype(np.float32)


def tile_mean_generator(path: Path, **kwargs) -> Path:
    """A generator that sets each tile's level from the whole tile, as image pooling does:
    ``sigmoid(LOCAL_W @ x + LOCAL_B + TILE_MEAN_W @ mean_over_the_input(x))``, so the tiles of
    one photo sit at different levels wherever the photo's mean changes from tile to tile."""
    metadata = kwargs.pop("metadata", contract_json(map_range=(0.0, 1.0)))
    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, "H", "W"])
    y = helper.make_tensor_value_info("maps", TensorProto.FLOAT, ["N", 10, "H", "W"])
    inits = [numpy_helper.from_array(LOCAL_W[:, :, None, None], "W"), numpy_helper.from_array(LOCAL_B, "B"),
             numpy_helper.from_array(TILE_MEAN_W[:, :, None, None], "V")]
    nodes = [helper.make_node("Conv", ["image", "W", "B"], ["local"], kernel_shape=[1, 1]),
             helper.make_node("GlobalAveragePool", ["image"], ["mean"]),
             helper.make_node("Conv", ["mean", "V"], ["level"], kernel_shape=[1, 1]),
             helper.make_node("Add", ["local", "level"], ["pre"]),
             helper.make_node("Sigmoid", ["pre"], ["maps"])]
    return _save(path, nodes, [x], [y], inits, metadata)


def local_reference(model_input: np.ndarray) -> np.ndarray:
    """Float64 output of :func:`local_generator` for ``(H, W, 3)`` model input -> ``(H, W, 10)``."""
    z = model_input.astype(np.float64) @ LOCAL_W.T.astype(np.float64) + LOCAL_B
    return 1.0 / (1.0 + np.exp(-z))


def blur_weight(kernel: int) -> np.ndarray:
    """``(10, 3, k, k)`` box blur: output channel ``o`` averages input channel ``o % 3``."""
    weight = np.zeros((10, 3, kernel, kernel), np.float32)
    for o in range(10):
        weight[o, o % 3] = 1.0 / kernel**2
    return weight


def blur_generator(path: Path, kernel: int = 3, **kwargs) -> Path:
    """k x k box blur of the [-1, 1] input; every map's range declared as [-1, 1]."""
    kwargs.setdefault("metadata", contract_json(map_range=(-1.0, 1.0)))
    return conv_generator(path, blur_weight(kernel), np.zeros(10, np.float32), **kwargs)


def circular_box_blur(model_input: np.ndarray, kernel: int) -> np.ndarray:
    """Float64 circular (periodic) box blur of ``(H, W, 3)`` -> ``(H, W, 10)`` channels as in :func:`blur_weight`."""
    x = model_input.astype(np.float64)
    acc = np.zeros_like(x)
    r = kernel // 2
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            acc += np.roll(x, (dy, dx), axis=(0, 1))
    acc /= kernel**2
    return acc[..., [o % 3 for o in range(10)]]


def polynomial_generator(path: Path, linear: np.ndarray, square: np.ndarray, bias: np.ndarray, *,
                         encoding: str = "linear") -> Path:
    """Per-pixel quadratic generator: ``maps = linear @ x + square @ x**2 + bias``, ranges declared [-1, 1].

    ``linear``, ``square``: ``(10, 3)``; ``bias``: ``(10,)``. With ``encoding="linear"`` the model
    input is ``x = 2 * photo - 1`` of the linear photo, so a zero ``square`` makes the model
    commute with area averaging (what the multi-scale blend's exactness needs).
    """
    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, "H", "W"])
    y = helper.make_tensor_value_info("maps", TensorProto.FLOAT, ["N", 10, "H", "W"])
    inits = [numpy_helper.from_array(linear.astype(np.float32)[:, :, None, None], "W1"),
             numpy_helper.from_array(square.astype(np.float32)[:, :, None, None], "W2"),
             numpy_helper.from_array(bias.astype(np.float32), "B")]
    nodes = [helper.make_node("Mul", ["image", "image"], ["sq"]),
             helper.make_node("Conv", ["image", "W1", "B"], ["lin"], kernel_shape=[1, 1]),
             helper.make_node("Conv", ["sq", "W2"], ["quad"], kernel_shape=[1, 1]),
             helper.make_node("Add", ["lin", "quad"], ["maps"])]
    return _save(path, nodes, [x], [y], inits, contract_json(map_range=(-1.0, 1.0), encoding=encoding))


def wrong_channels_generator(path: Path) -> Path:
    """Outputs 8 channels while its metadata needs 10."""
    rng = np.random.default_rng(1)
    return conv_generator(path, rng.normal(size=(8, 3, 1, 1)).astype(np.float32), np.zeros(8, np.float32))


def shifted_contract_json() -> str:
    """Metadata whose maps are laid out in reverse (specular first), to test channel selection."""
    doc = json.loads(contract_json(map_range=(0.0, 1.0)))
    start = 0
    for name in reversed(MAP_NAMES):
        n = CHANNEL_SLICES[name].stop - CHANNEL_SLICES[name].start
        doc["output"]["maps"][name]["channels"] = [start, start + n]
        start += n
    return json.dumps(doc)


__all__ = [
    "LOCAL_W", "LOCAL_B", "contract_json", "conv_generator", "local_generator", "local_reference",
    "blur_weight", "blur_generator", "circular_box_blur", "polynomial_generator", "wrong_channels_generator",
    "shifted_contract_json", "TILE_MEAN_W", "tile_mean_generator",
]
