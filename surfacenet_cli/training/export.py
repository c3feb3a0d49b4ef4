"""Export a trained generator to ONNX with the SurfaceNet contract, verified against PyTorch.

:func:`export_onnx` builds the generator from a checkpoint (``generator_config`` +
``generator`` state_dict), exports it with dynamic batch, height and width (opset ≥ 17), writes
the ``surfacenet`` metadata entry (:mod:`surfacenet_cli.contract` plus extras: architecture and
config, parameter count, GFLOPs, map encodings, training data summary, validation metrics,
export details, tile advice), runs the file through onnxruntime on random inputs at two sizes,
one non-square and one with batch 2, and refuses to write it unless it passes the
:class:`ParityRule`: against a float64 PyTorch reference, the graph's error may be at most a small
multiple of PyTorch's own float32 error (plus a floor of about one float32 step of the maps), so
that float32 rounding noise, which differs between CPUs' kernels and grows where a model amplifies
it (a fresh or barely trained one), never fails an export, and a wrong graph still does.
``quantize="int8"`` then quantises the verified graph with
``onnxruntime.quantization`` (static, QDQ, per-channel int8 weights and uint8 activations on the
convolutions only; the heads' sigmoid/tanh/normalisation stay float), calibrated on rendered
procedural materials, and checks the result still runs at both sizes.

The output file appears atomically: everything is built in temporary files beside it and moved
into place with ``os.replace`` only after verification.
"""

from __future__ import annotations

import contextlib
import copy
import datetime as _dt
import json
import os
import tempfile
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import __version__
from ..contract import METADATA_KEY, ModelContract, default_contract
from ..conventions import MAPS
from ..errors import InputError, ModelError
from ..light import LIGHT_ENCODING
from .checkpoint import inference_weights
from .networks import SurfaceNetGenerator, build_generator, count_flops, count_parameters

__all__ = [
    "EXPORTERS",
    "QUANTIZATIONS",
    "CALIBRATIONS",
    "VERIFY_SHAPES",
    "PARITY_RULE",
    "ParityRule",
    "ExportReport",
    "generator_from_checkpoint",
    "model_contract",
    "export_onnx",
    "trained_tile",
    "default_overlap",
]

EXPORTERS = ("legacy", "dynamo")
QUANTIZATIONS = ("int8",)
CALIBRATIONS = ("procedural", "random")
#: (batch, height, width) of the parity check: one square with batch 2, one non-square.
VERIFY_SHAPES: tuple[tuple[int, int, int], ...] = ((2, 256, 256), (1, 192, 320))


#: float32's spacing at 1.0 (2**-23): the last bit of a map value near 1.
_F32_STEP = float(np.finfo(np.float32).eps)


def _rms(error: np.ndarray) -> float:
    value = float(np.sqrt(np.mean(np.square(error))))
    return value if np.isfinite(value) else float("inf")


def _max_abs(error: np.ndarray) -> float:
    value = float(np.max(np.abs(error)))
    return value if np.isfinite(value) else float("inf")


@dataclass(frozen=True)
class ParityRule:
    """When an exported graph counts as the PyTorch model it came from.

    For each verification input, with ``ref`` the generator's output computed by PyTorch in
    float64 (its weights and buffers cast up; the maps' final activation runs in float32, which
    bounds the reference at ~1e-7), ``e_onnx = onnxruntime − ref`` and
    ``e_fp32 = PyTorch float32 − ref``, the graph passes if both

        rms(e_onnx)  <= rms_factor · rms(e_fp32)  + rms_floor
        max|e_onnx| <= max_factor · max|e_fp32| + max_floor

    hold (RMS and max over every output value of the batch). PyTorch's float32 error measures how
    much this model amplifies float32 rounding: trained models stay near the maps' last bit
    (rms 2e-8 to 9e-8, max 2e-7 to 1e-6), the 6-step ``compact-cpu`` model reaches rms 1.2e-6 and
    max 1e-4 to 3e-4 on its normals. A correct graph's error is the same kind of noise from other
    kernels (onnxruntime's; PyTorch's oneDNN for another ISA): pairs of them measured RMS ratios
    of 0.6-1.5 and max ratios of 0.3-4.7 (docs/training.md), so ``4`` and ``16`` leave a margin.
    A wrong graph's error is not rounding: a weight 1 % off, a swapped channel or a dropped bias
    moved the maps of the tests' models 11 to 55,000 times past these limits.
    The floors (one and eight float32 steps at 1.0, ``2**-23`` = 1.2e-7 and 9.5e-7; the maps lie
    in [-1, 1]) keep a model whose float32 maps happen to be exact from failing on onnxruntime's
    own last-bit rounding.
    """

    rms_factor: float = 4.0
    rms_floor: float = _F32_STEP
    max_factor: float = 16.0
    max_floor: float = 8 * _F32_STEP

    def measure(self, exported: np.ndarray, fp32: np.ndarray, reference: np.ndarray) -> dict[str, float]:
        """The errors and limits for one input's outputs (same shapes).

        Returns:
            ``onnx_rms``, ``onnx_max`` (exported vs reference), ``pytorch_rms``, ``pytorch_max``
            (float32 PyTorch vs reference), ``onnx_vs_pytorch_max`` (max |exported − float32|),
            ``rms_limit`` and ``max_limit``; inf where a value is not finite.
        """
        ref = np.asarray(reference, dtype=np.float64)
        out = np.asarray(exported, dtype=np.float64)
        f32 = np.asarray(fp32, dtype=np.float64)
        values = {"onnx_rms": _rms(out - ref), "onnx_max": _max_abs(out - ref),
                  "pytorch_rms": _rms(f32 - ref), "pytorch_max": _max_abs(f32 - ref),
                  "onnx_vs_pytorch_max": _max_abs(out - f32)}
        values["rms_limit"] = self.rms_factor * values["pytorch_rms"] + self.rms_floor
        values["max_limit"] = self.max_factor * values["pytorch_max"] + self.max_floor
        return values

    @staticmethod
    def accepts(values: Mapping[str, float]) -> bool:
        """Whether :meth:`measure`'s ``values`` pass (never where PyTorch's own error is not finite)."""
        return bool(np.isfinite(values["pytorch_rms"]) and np.isfinite(values["pytorch_max"])
                and values["onnx_rms"] <= values["rms_limit"] and values["onnx_max"] <= values["max_limit"])

    def describe(self) -> str:
        """The rule in one line, for the metadata and messages."""
        return (f"per input, vs a float64 PyTorch reference: rms(onnx error) <= {self.rms_factor:g} x "
                f"rms(PyTorch float32 error) + {self.rms_floor:.3g} and max(onnx error) <= {self.max_factor:g} x "
                f"max(PyTorch float32 error) + {self.max_floor:.3g}")


#: The rule every export must pass.
PARITY_RULE = ParityRule()


@contextlib.contextmanager
def _ieee_math() -> Iterator[None]:
    """Plain float32/float64 arithmetic for tracing and for the PyTorch side of the check, whatever
    the caller has set: no autocast (a bf16 training process that exports would otherwise trace
    casts into the graph and measure a bf16 reference) and no reduced-precision oneDNN math
    (``fp32_precision`` "bf16"/"tf32", set e.g. by ``set_float32_matmul_precision("medium")``)."""
    backends = [getattr(torch.backends.mkldnn, name, None) for name in ("conv", "matmul")]
    saved = [(b, b.fp32_precision) for b in backends if b is not None and hasattr(b, "fp32_precision")]
    try:
        for backend, _ in saved:
            backend.fp32_precision = "ieee"
        with torch.autocast("cpu", enabled=False):
            yield
    finally:
        for backend, value in saved:
            backend.fp32_precision = value


def default_overlap(tile_size: int) -> int:
    """Tile overlap advised with ``tile_size``: 64 px where that is under half the tile, else a
    quarter of the tile (128-px tiles: 32)."""
    return 64 if 2 * 64 < tile_size else tile_size // 4


def trained_tile(checkpoint: Mapping[str, Any]) -> tuple[int, int]:
    """``(tile_size, tile_overlap)`` to advise for a checkpoint: the largest crop side its run has
    trained at by its step, and :func:`default_overlap`.

    With a crop curriculum (``config.crop_schedule``) that is the largest side of the phases the
    run's steps so far have entered; without one, ``config.crop_size``; 256 when the config names
    neither. Why: the generator reads tiles larger than its crops worse. A run that had trained at
    96/128-px crops only lost 0.015 in flash diffuse and 0.045 in natural-light diffuse RMSE at
    256-px tiles against 128-px ones, and the overlap was not the reason (docs/training-log.md,
    session 10).
    """
    from .curriculum import largest_crop, parse_crop_schedule

    config = checkpoint.get("config") or {}
    crop = int(config.get("crop_size", 256))
    side = largest_crop(parse_crop_schedule(config.get("crop_schedule"), crop), int(checkpoint.get("step") or 0),
                        int(config.get("steps", 1)), default=crop)
    return side, default_overlap(side)


@dataclass(frozen=True)
class ExportReport:
    """What :func:`export_onnx` wrote and measured.

    Attributes:
        path: the ONNX file.
        contract: the metadata written into it.
        parameters, gflops: generator size; GFLOPs per 256² forward (2 × conv/linear MACs).
        parity: ``"BxHxW" ->`` :meth:`ParityRule.measure`'s errors and limits of the float32 graph.
        quantized: int8 vs PyTorch: ``"BxHxW" -> {"max_abs_diff", "mean_abs_diff"}`` (empty
            without quantisation).
        size_bytes: size of the written file.
    """

    path: Path
    contract: ModelContract
    parameters: int
    gflops: float
    opset: int
    exporter: str
    parity: Mapping[str, Mapping[str, float]]
    quantized: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    size_bytes: int = 0


def generator_from_checkpoint(checkpoint: Mapping[str, Any], source: str = "checkpoint") -> SurfaceNetGenerator:
    """The checkpoint's generator with its :func:`.checkpoint.inference_weights` loaded (strict; the
    weight average where there is one), in eval mode, float32, on the CPU."""
    try:
        config = dict(checkpoint["generator_config"])
        state = inference_weights(checkpoint)
    except (KeyError, TypeError, AttributeError):
        raise ModelError(f"{source}: not a surfacenet checkpoint (needs 'generator' and 'generator_config')") from None
    config.pop("backbone_weights", None)  # the weights are in the state_dict
    try:
        gen = build_generator(config)
    except ValueError as exc:
        raise ModelError(f"{source}: bad generator_config: {exc}") from None
    state = {k.removeprefix("module."): v for k, v in state.items()}
    try:
        gen.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()
        raise ModelError(f"{source}: generator weights do not fit its config ({' '.join(first[:2])[:300]})") from None
    return gen.float().cpu().eval()


def _jsonable(value: Any) -> Any:
    def default(obj: Any) -> Any:
        if isinstance(obj, (np.generic,)):
            return obj.item()
        if isinstance(obj, (np.ndarray, torch.Tensor)):
            # Small arrays (e.g. a metric vector) as lists; big ones (RNG states) only by shape.
            size = obj.numel() if isinstance(obj, torch.Tensor) else obj.size
            return obj.tolist() if size <= 64 else f"<array {tuple(obj.shape)}>"
        return str(obj)

    return json.loads(json.dumps(value, default=default))


def _map_encodings() -> dict[str, Any]:
    return {
        name: {
            "channels": spec.channels,
            "range": list(spec.value_range),
            "integer_file_encoding": spec.integer_encoding,
            "float_file_encoding": spec.float_encoding,
        }
        for name, spec in MAPS.items()
    } | {
        "notes": "in-memory values are linear; normals unit-length tangent space, +Y up (OpenGL), z > 0; "
                 "roughness is perceptual (GGX alpha = r^2)"
    }


def model_contract(
    checkpoint: Mapping[str, Any],
    gen: SurfaceNetGenerator,
    *,
    name: str | None = None,
    version: str | None = None,
    tile_size: int = 256,
    tile_overlap: int = 64,
    export: Mapping[str, Any] | None = None,
    tile_level: bool = False,
) -> ModelContract:
    """The contract and extras for ``gen`` trained as ``checkpoint`` says."""
    config = checkpoint.get("config") or {}
    data = checkpoint.get("data") or (config.get("data") if isinstance(config, Mapping) else None)
    step = checkpoint.get("step")
    extras = {
        "model": {
            "architecture": "SurfaceNet generator: atrous ResNet (output stride 8) + ASPP, transposed-conv "
                            "decoder with input-image skips"
                            + (" and encoder-feature skips at 1/4 and 1/2" if gen.encoder_skips else "")
                            + ", shared full-resolution features, one head per map",
            "config": gen.config,
            "parameters": count_parameters(gen),
            "gflops_per_256px": round(count_flops(gen, torch.zeros(1, _input_channels(gen), 256, 256)) / 1e9, 3),
            "flops_counted": "2 x multiply-accumulates of convolution and linear layers",
        },
        "map_encodings": _map_encodings(),
        "training": {
            "step": step,
            "wall_seconds": checkpoint.get("wall_seconds"),
            "data": data,
            "config": config,
        },
        "metrics": checkpoint.get("metrics") or {},
        "export": dict(export or {}),
    }
    return default_contract(
        light=LIGHT_ENCODING if gen.light_channels else None,
        name=name or f"surfacenet-{gen.config['name']}",
        version=version or f"{__version__}+step{step if step is not None else 0}",
        tile_size=tile_size,
        tile_overlap=tile_overlap,
        extras=_jsonable(extras),
        tile_level=tile_level,
    )


def _input_channels(gen: SurfaceNetGenerator) -> int:
    """The exported graph's input channels: the photo's 3, then the light channels if any."""
    return 3 + gen.light_channels


def _export_graph(gen: SurfaceNetGenerator, path: Path, *, opset: int, exporter: str, input_name: str,
                  output_name: str) -> None:
    example = (torch.rand(1, _input_channels(gen), 64, 64) * 2 - 1,)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the exporters' deprecation/tracer chatter is not for users
        if exporter == "legacy":
            axes = {0: "batch", 2: "height", 3: "width"}
            torch.onnx.export(gen, example, str(path), dynamo=False, opset_version=opset,
                              input_names=[input_name], output_names=[output_name],
                              dynamic_axes={input_name: axes, output_name: axes}, do_constant_folding=True)
        else:
            from torch.export import Dim

            # H and W are multiples of 8 (the decoder's skips need it): say so to torch.export.
            h8, w8 = Dim("height_8", min=1, max=8192), Dim("width_8", min=1, max=8192)
            shapes = {"image": {0: Dim("batch", min=1, max=4096), 2: 8 * h8, 3: 8 * w8}}
            program = torch.onnx.export(gen, example, None, dynamo=True, opset_version=opset,
                                        input_names=[input_name], output_names=[output_name],
                                        dynamic_shapes=shapes, verbose=False)
            program.save(str(path))


def _session(path: Path, threads: int | None):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.log_severity_level = 3
    if threads:
        options.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])


def _check_dynamic(path: Path, session: Any) -> None:
    inp = session.get_inputs()[0]
    if len(inp.shape) != 4 or any(isinstance(d, int) for d in (inp.shape[0], inp.shape[2], inp.shape[3])):
        raise ModelError(f"{path}: exported graph input {inp.name!r} is not dynamic in batch/height/width: {inp.shape}")


def _verify_inputs(gen: SurfaceNetGenerator, shapes: Sequence[tuple[int, int, int]]) -> Iterator[tuple[str, np.ndarray]]:
    """``("BxHxW", photo)`` for each verification shape: uniform noise in [-1, 1], fixed seed."""
    rng = np.random.default_rng(20210)
    for batch, height, width in shapes:
        photo = rng.uniform(-1.0, 1.0, size=(batch, _input_channels(gen), height, width)).astype(np.float32)
        yield f"{batch}x{height}x{width}", photo


def _run_graph(session: Any, photo: np.ndarray, key: str, want: tuple[int, ...], input_name: str,
               output_name: str) -> np.ndarray:
    (out,) = session.run([output_name], {input_name: photo})
    if out.shape != want:
        raise ModelError(f"exported graph gives shape {out.shape} for input {key}, PyTorch {want}")
    return out


def _parity(gen: SurfaceNetGenerator, session: Any, shapes: Sequence[tuple[int, int, int]], input_name: str,
            output_name: str, rule: ParityRule, source: str) -> dict[str, dict[str, float]]:
    """:meth:`ParityRule.measure` at each shape: the graph and PyTorch float32 against PyTorch float64."""
    reference = copy.deepcopy(gen).double()
    result = {}
    for key, photo in _verify_inputs(gen, shapes):
        with torch.no_grad(), _ieee_math():
            fp32 = gen(torch.from_numpy(photo)).numpy()
            ref = reference(torch.from_numpy(photo).double()).double().numpy()
        if not (np.isfinite(fp32).all() and np.isfinite(ref).all()):
            raise ModelError(f"{source}: the generator's own PyTorch outputs are not finite for input {key}; "
                             "nothing written")
        out = _run_graph(session, photo, key, fp32.shape, input_name, output_name)
        result[key] = rule.measure(out, fp32, ref)
    return result


def _compare(gen: SurfaceNetGenerator, session: Any, shapes: Sequence[tuple[int, int, int]], input_name: str,
             output_name: str) -> dict[str, dict[str, float]]:
    """Max and mean |graph − PyTorch float32| at each shape (the int8 graph's report)."""
    result = {}
    for key, photo in _verify_inputs(gen, shapes):
        with torch.no_grad(), _ieee_math():
            ref = gen(torch.from_numpy(photo)).numpy()
        out = _run_graph(session, photo, key, ref.shape, input_name, output_name)
        diff = np.abs(out.astype(np.float64) - ref.astype(np.float64))
        result[key] = {"max_abs_diff": float(diff.max()) if np.isfinite(diff).all() else float("inf"),
                       "mean_abs_diff": float(diff.mean())}
    return result


def _calibration_inputs(kind: str, count: int, size: int = 256, seed: int = 7,
                        light_channels: int = 0) -> list[np.ndarray]:
    """Photos in the model's input domain for int8 calibration: rendered procedural materials
    (the distribution the model was trained on), with the light channels capture would estimate
    for them, or uniform noise (fast, for tests)."""
    if kind == "random":
        rng = np.random.default_rng(seed)
        return [rng.uniform(-1, 1, size=(1, 3 + light_channels, size, size)).astype(np.float32) for _ in range(count)]
    from .datasets import ProceduralDataset
    from .validation import capture_light_channels

    stream = iter(ProceduralDataset(size=size, crop_size=size, seed=seed, image="render"))
    out = []
    for _ in range(count):
        photo = next(stream)["image"].numpy()
        x = photo * 2.0 - 1.0
        if light_channels:
            x = np.concatenate([x, capture_light_channels(photo)])
        out.append(x[None].astype(np.float32))
    return out


def _quantize_int8(source: Path, target: Path, inputs: list[np.ndarray], input_name: str) -> None:
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class _Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._it = iter(inputs)

        def get_next(self) -> dict[str, np.ndarray] | None:
            x = next(self._it, None)
            return None if x is None else {input_name: x}

    prepared = target.with_name(target.name + ".pre.onnx")
    try:
        # Symbolic shape inference cannot resolve the dynamic H/W arithmetic; ONNX's own suffices.
        quant_pre_process(str(source), str(prepared), skip_symbolic_shape=True)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            quantize_static(str(prepared), str(target), _Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            op_types_to_quantize=["Conv", "ConvTranspose"])
    finally:
        prepared.unlink(missing_ok=True)
        for extra in target.parent.glob(target.name + "*.data"):
            extra.unlink(missing_ok=True)


def _write_metadata(path: Path, contract: ModelContract, doc: str) -> None:
    import onnx

    model = onnx.load(str(path))
    del model.metadata_props[:]
    entry = model.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, contract.to_json()
    model.doc_string = doc
    model.producer_name = "surfacenet"
    model.producer_version = __version__
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


def export_onnx(
    checkpoint: str | os.PathLike[str] | Mapping[str, Any],
    output: str | os.PathLike[str],
    *,
    name: str | None = None,
    version: str | None = None,
    opset: int = 17,
    exporter: str = "legacy",
    quantize: str | None = None,
    calibration: str = "procedural",
    calibration_count: int = 8,
    calibration_size: int = 256,
    tile_size: int | None = None,
    tile_overlap: int | None = None,
    tile_level: bool = False,
    verify_shapes: Sequence[tuple[int, int, int]] = VERIFY_SHAPES,
    parity_rule: ParityRule = PARITY_RULE,
    threads: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> ExportReport:
    """Export, verify and (optionally) quantise; write ``output`` atomically.

    Args:
        checkpoint: a checkpoint file or an already loaded checkpoint dict.
        output: the ``.onnx`` file to write (replaced if it exists, only on success).
        name, version: model name/version in the metadata (default ``surfacenet-<config>`` and
            ``<package version>+step<N>``).
        opset: ONNX opset, ≥ 17 (the ``dynamo`` exporter needs ≥ 18).
        exporter: ``"legacy"`` (TorchScript-based, fast) or ``"dynamo"`` (torch.export-based).
        quantize: None or ``"int8"``.
        calibration, calibration_count, calibration_size: int8 calibration inputs (``procedural``
            renders or ``random`` noise), how many, and their side.
        tile_size, tile_overlap: tiling advice written into the contract (None: the checkpoint's
            :func:`trained_tile`; an overlap left None with a given size: :func:`default_overlap`).
        tile_level: advise capture to level the tiles against each other (``tile.level`` of the
            contract; :mod:`surfacenet_cli.tiling`), for a model whose tiles sit at their own levels.
        verify_shapes: ``(batch, height, width)`` inputs of the parity check (multiples of 8).
        parity_rule: when the float32 graph counts as the PyTorch model (:class:`ParityRule`).
        progress: called with a short stage description before each stage.
    Raises:
        ModelError: unreadable checkpoint, weights that do not fit, export or parity failure.
        ValueError: bad arguments (unknown exporter/quantisation, opset too low).
    """
    if exporter not in EXPORTERS:
        raise ValueError(f"unknown exporter {exporter!r}; valid: {', '.join(EXPORTERS)}")
    if quantize is not None and quantize not in QUANTIZATIONS:
        raise ValueError(f"unknown quantisation {quantize!r}; valid: {', '.join(QUANTIZATIONS)}")
    if calibration not in CALIBRATIONS:
        raise ValueError(f"unknown calibration {calibration!r}; valid: {', '.join(CALIBRATIONS)}")
    min_opset = 18 if exporter == "dynamo" else 17
    if opset < min_opset:
        raise ValueError(f"opset {opset} is too low for the {exporter} exporter (needs >= {min_opset})")
    if any(h % 8 or w % 8 for _, h, w in verify_shapes):
        raise ValueError(f"verify shapes must have H and W multiples of 8, got {list(verify_shapes)}")
    say = progress or (lambda _stage: None)
    output = Path(output)
    if isinstance(checkpoint, Mapping):
        ckpt, source = checkpoint, "checkpoint"
    else:
        from .checkpoint import load_checkpoint

        say("loading checkpoint")
        ckpt, source = load_checkpoint(checkpoint), str(checkpoint)
    gen = generator_from_checkpoint(ckpt, source)
    if tile_size is None:
        tile_size = trained_tile(ckpt)[0]
    if tile_overlap is None:
        tile_overlap = default_overlap(tile_size)
    if tile_size % 8 or not 0 <= 2 * tile_overlap < tile_size:
        raise InputError(f"tile advice {tile_size}/{tile_overlap}: the side must be a multiple of 8 and the overlap "
                         "under half of it")
    if output.is_dir():
        raise ModelError(f"{output}: is a folder; give the .onnx file to write")
    try:
        output.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{output.name}.", suffix=".tmp.onnx", dir=output.parent)
    except OSError as exc:
        raise ModelError(f"{output}: cannot write here ({exc.strerror or exc})") from None
    os.close(fd)
    tmp = Path(tmp_name)
    tmp_q = tmp.with_name(tmp.name.replace(".tmp.onnx", ".int8.tmp.onnx"))
    input_name, output_name = "image", "maps"
    try:
        say(f"exporting ({exporter}, opset {opset})")
        try:
            with _ieee_math():
                _export_graph(gen, tmp, opset=opset, exporter=exporter, input_name=input_name,
                              output_name=output_name)
        except Exception as exc:  # exporter failures come in many types
            raise ModelError(f"{source}: ONNX export failed ({type(exc).__name__}: {str(exc)[:300]})") from None
        say("verifying against PyTorch")
        try:
            session = _session(tmp, threads)
        except Exception as exc:  # onnxruntime raises its own exception types
            raise ModelError(f"{output}: onnxruntime cannot load the exported graph ({' '.join(str(exc).split())[:300]}); "
                             "nothing written") from None
        _check_dynamic(output, session)
        parity = _parity(gen, session, verify_shapes, input_name, output_name, parity_rule, source)
        failed = {k: v for k, v in parity.items() if not parity_rule.accepts(v)}
        if failed:
            details = "; ".join(f"{k}: rms {v['onnx_rms']:.2g} (limit {v['rms_limit']:.2g}), "
                                f"max {v['onnx_max']:.2g} (limit {v['max_limit']:.2g})" for k, v in failed.items())
            raise ModelError(f"{output}: exported graph differs from PyTorch by more than float32 rounding "
                             f"(error vs float64 reference, {details}); nothing written")
        export_info: dict[str, Any] = {
            "exporter": exporter,
            "opset": opset,
            "torch": torch.__version__,
            "created_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "parity_rule": parity_rule.describe(),
            "parity": parity,
            "parity_max_abs_diff": {k: v["onnx_vs_pytorch_max"] for k, v in parity.items()},
            "quantization": None,
            "eval_hint": "surfacenet eval --model THIS.onnx ... reports the paper metrics of this file",
        }
        final, quantized = tmp, {}
        if quantize == "int8":
            say(f"calibrating int8 on {calibration_count} {calibration} inputs")
            inputs = _calibration_inputs(calibration, calibration_count, calibration_size, light_channels=gen.light_channels)
            say("quantising")
            try:
                _quantize_int8(tmp, tmp_q, inputs, input_name)
            except Exception as exc:  # onnxruntime.quantization raises assorted types
                raise ModelError(f"{output}: int8 quantisation failed ({type(exc).__name__}: {str(exc)[:300]})") from None
            session_q = _session(tmp_q, threads)
            _check_dynamic(output, session_q)
            quantized = _compare(gen, session_q, verify_shapes, input_name, output_name)
            if not all(np.isfinite(v["max_abs_diff"]) for v in quantized.values()):
                raise ModelError(f"{output}: the int8 graph produces non-finite values; nothing written")
            export_info["quantization"] = {
                "type": "int8 static, QDQ, per-channel weights (int8), activations uint8, Conv/ConvTranspose only",
                "calibration": f"{calibration_count} {calibration} {calibration_size}x{calibration_size} inputs",
                "vs_pytorch_fp32": quantized,
            }
            final = tmp_q
        contract = model_contract(ckpt, gen, name=name, version=version, tile_size=tile_size,
                                  tile_overlap=tile_overlap, export=export_info, tile_level=tile_level)
        doc = (f"{contract.name} {contract.version}: photo (B,3,H,W) sRGB in [-1,1], H and W multiples of 8 -> "
               f"maps (B,10,H,W) diffuse|normal|roughness|specular. Metadata key '{METADATA_KEY}' has the contract.")
        _write_metadata(final, contract, doc)
        _session(final, threads)  # still loads after the metadata rewrite
        os.chmod(final, 0o644)
        os.replace(final, output)
    finally:
        tmp.unlink(missing_ok=True)
        tmp_q.unlink(missing_ok=True)
    gflops = contract.extras["model"]["gflops_per_256px"]
    return ExportReport(path=output, contract=contract, parameters=count_parameters(gen), gflops=gflops,
                        opset=opset, exporter=exporter, parity=parity,
                        quantized=quantized, size_bytes=output.stat().st_size)
