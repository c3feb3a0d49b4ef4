"""The onnxruntime session of a SurfaceNet generator: resolve, load, validate, pre/postprocess.

A :class:`Generator` is an ONNX model that honours the contract of :mod:`surfacenet_cli.contract`
(read from the model's ``surfacenet`` metadata, never assumed): its graph input and output are
checked against the contract when the model is loaded, so a wrong model fails at once with a
:class:`~surfacenet_cli.errors.ModelError` naming the file instead of deep inside a batch.

Model resolution (:func:`resolve_model_path`): ``--model PATH`` > environment variable
``SURFACENET_MODEL`` > the shipped default ``surfacenet-compact.onnx`` (:func:`default_model_path`:
the copy installed inside the package, ``surfacenet_cli/models/``, which a wheel or a
non-editable install carries; else the source checkout's ``models/`` beside the package, which is
where an editable install or ``PYTHONPATH=checkout`` finds it).

Numpy and onnxruntime only: part of the capture path.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .colorspace import linear_to_srgb
from .contract import METADATA_KEY, ModelContract, parse_contract
from .conventions import MAP_NAMES, MAPS
from .errors import ModelError

__all__ = [
    "MODEL_ENV_VAR",
    "DEFAULT_MODEL_NAME",
    "default_model_candidates",
    "default_model_path",
    "resolve_model_path",
    "Generator",
    "load_generator",
    "output_affine",
    "finish_maps",
]

MODEL_ENV_VAR = "SURFACENET_MODEL"
DEFAULT_MODEL_NAME = "surfacenet-compact.onnx"

# Rows converted per step by the in-place preprocessing, so temporaries stay small on 8192² photos.
_ROW_CHUNK = 256


def default_model_candidates() -> tuple[Path, Path]:
    """Where the shipped model is looked for, in order.

    1. ``surfacenet_cli/models/surfacenet-compact.onnx``: the copy that ``setup.py`` puts into the
       package when a wheel is built (installed wheels, non-editable ``pip install .``);
    2. ``models/surfacenet-compact.onnx`` in the folder above the package: its one committed
       copy, in a source checkout (editable installs, ``PYTHONPATH=checkout``).
    """
    package = Path(__file__).resolve().parent
    return package / "models" / DEFAULT_MODEL_NAME, package.parent / "models" / DEFAULT_MODEL_NAME


def default_model_path() -> Path:
    """The shipped model: the first of :func:`default_model_candidates` that is a file.

    When neither is, the installed location (the first), which :func:`resolve_model_path`
    reports as not installed.
    """
    candidates = default_model_candidates()
    return next((p for p in candidates if p.is_file()), candidates[0])


def resolve_model_path(explicit: str | os.PathLike[str] | None = None) -> tuple[Path, str]:
    """The model file to use and where the choice came from (``--model``, the env var, default).

    Raises:
        ModelError: when the chosen file does not exist (the message says which source chose it).
    """
    if explicit is not None:
        path, source = Path(explicit), "--model"
    elif os.environ.get(MODEL_ENV_VAR):
        path, source = Path(os.environ[MODEL_ENV_VAR]), MODEL_ENV_VAR
    else:
        path, source = default_model_path(), "default model"
    if not path.is_file():
        if source == "default model":
            raise ModelError(
                f"{path}: the default model is not installed; pass --model PATH or set {MODEL_ENV_VAR}"
            )
        what = "is a folder, not a model file" if path.is_dir() else "does not exist"
        raise ModelError(f"{path}: model file {what} (from {source})")
    return path, source


def output_affine(contract: ModelContract, maps: Sequence[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Select and rescale the model's output channels into the conventions.

    Returns:
        ``(channels, scale, offset)``: for the requested ``maps`` in canonical order, the model
        output channel of each result channel (int64), and float32 ``scale``/``offset`` that map
        the model's range of that map onto the convention's range: ``value * scale + offset``.
    """
    channels, scale, offset = [], [], []
    for name in MAP_NAMES:
        if name not in maps:
            continue
        spec = contract.maps[name]
        lo, hi = spec.range
        clo, chi = MAPS[name].value_range
        s = (chi - clo) / (hi - lo)
        for ch in range(spec.start, spec.stop):
            channels.append(ch)
            scale.append(s)
            offset.append(clo - lo * s)
    return np.asarray(channels, np.int64), np.asarray(scale, np.float32), np.asarray(offset, np.float32)


def finish_maps(stack: np.ndarray, maps: Sequence[str]) -> dict[str, np.ndarray]:
    """Split a blended ``(H, W, C)`` stack of the requested maps into per-map arrays, in place.

    Each map is clipped to its convention range; normals are renormalised to unit length (a
    blend of unit vectors is shorter than 1), a zero vector becoming the flat normal (0, 0, 1).

    Returns:
        ``{map: (H, W, channels) float32 view of stack}`` in canonical order.
    """
    out: dict[str, np.ndarray] = {}
    start = 0
    for name in MAP_NAMES:
        if name not in maps:
            continue
        spec = MAPS[name]
        view = stack[..., start: start + spec.channels]
        start += spec.channels
        for r0 in range(0, view.shape[0], _ROW_CHUNK):
            rows = view[r0: r0 + _ROW_CHUNK]
            np.clip(rows, *spec.value_range, out=rows)
            if name == "normal":
                length = np.sqrt(np.einsum("...c,...c->...", rows, rows))[..., None]
                flat = length[..., 0] < 1e-8
                np.divide(rows, np.maximum(length, 1e-8), out=rows)
                rows[flat] = np.asarray(spec.neutral, np.float32)
        out[name] = view
    return out


def _dims(shape: Sequence[Any]) -> str:
    return "x".join(str(d) if isinstance(d, int) else "?" for d in shape)


@dataclass(frozen=True)
class Generator:
    """A loaded, validated SurfaceNet generator.

    Attributes:
        path: the model file.
        contract: parsed from the model's metadata.
        sha256: hex digest of the model file (written into the output metadata).
        session: the ``onnxruntime.InferenceSession`` (CPU).
    """

    path: Path
    contract: ModelContract
    sha256: str
    session: Any

    @property
    def name(self) -> str:
        return self.contract.name

    def preprocess(self, image: np.ndarray) -> np.ndarray:
        """Map a photo into the model's input domain, in place.

        Args:
            image: ``(H, W, 3)`` float32 linear sRGB (as :func:`surfacenet_cli.io.read_image`
                returns it), or ``(H, W, 3 + L)`` with the light channels after the photo's
                (:mod:`surfacenet_cli.light`), which are left as they are. Overwritten.

        Returns:
            ``image``, its photo channels now clipped to [0, 1], encoded as the contract says
            (sRGB or linear) and mapped affinely from [0, 1] onto the contract's input range.
        """
        lo, hi = self.contract.input.range
        srgb = self.contract.input.encoding == "srgb"
        for r0 in range(0, image.shape[0], _ROW_CHUNK):
            rows = image[r0: r0 + _ROW_CHUNK, :, :3]
            np.clip(rows, 0.0, 1.0, out=rows)
            if srgb:
                rows[...] = linear_to_srgb(rows)
            rows *= np.float32(hi - lo)
            rows += np.float32(lo)
        return image

    def infer(self, batch: np.ndarray) -> np.ndarray:
        """Run the model: ``(B, C, h, w)`` float32 in the input domain (``C`` the contract's input
        channels) -> ``(B, K, h, w)`` raw output."""
        (out,) = self.session.run([self.contract.output_name], {self.contract.input.name: batch})
        return out


def _validate(path: Path, contract: ModelContract, session: Any) -> None:
    inputs, outputs = session.get_inputs(), session.get_outputs()
    want_in, want_out = contract.input.name, contract.output_name
    if len(inputs) != 1:
        names = ", ".join(i.name for i in inputs)
        raise ModelError(f"{path}: model must have exactly one input ({want_in!r}), it has {len(inputs)}: {names}")
    inp = inputs[0]
    if inp.name != want_in:
        raise ModelError(f"{path}: model input is named {inp.name!r} but its metadata says {want_in!r}")
    if inp.type != "tensor(float)":
        raise ModelError(f"{path}: model input {inp.name!r} must be float32, it is {inp.type}")
    if len(inp.shape) != 4:
        raise ModelError(f"{path}: model input {inp.name!r} must be NCHW (rank 4), it is {_dims(inp.shape)}")
    if isinstance(inp.shape[1], int) and inp.shape[1] != contract.input.channels:
        raise ModelError(f"{path}: model input must have {contract.input.channels} channels, it has {inp.shape[1]}")
    if isinstance(inp.shape[2], int) or isinstance(inp.shape[3], int):
        raise ModelError(
            f"{path}: model input has a fixed size {_dims(inp.shape)}; tiled capture needs variable height and width"
        )
    matches = [o for o in outputs if o.name == want_out]
    if not matches:
        names = ", ".join(repr(o.name) for o in outputs)
        raise ModelError(f"{path}: model has no output {want_out!r} (its outputs: {names})")
    out = matches[0]
    if out.type != "tensor(float)":
        raise ModelError(f"{path}: model output {out.name!r} must be float32, it is {out.type}")
    if len(out.shape) != 4:
        raise ModelError(f"{path}: model output {out.name!r} must be NCHW (rank 4), it is {_dims(out.shape)}")
    channels = out.shape[1]
    if not isinstance(channels, int):
        return
    if channels < contract.output_channels:
        raise ModelError(
            f"{path}: model output {out.name!r} has {channels} channels, its metadata needs {contract.output_channels}"
        )


def load_generator(path: str | os.PathLike[str], *, threads: int | None = None) -> Generator:
    """Load and validate a generator on the CPU.

    Args:
        path: the ONNX file.
        threads: onnxruntime intra-op threads (``None`` or 0: onnxruntime's default, all cores).

    Raises:
        ModelError: missing, unreadable or corrupt file, no/invalid ``surfacenet`` metadata, or a
            graph whose input/output names, types, ranks or channel counts contradict it.
    """
    import onnxruntime as ort

    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ModelError(f"{path}: model file does not exist") from None
    except IsADirectoryError:
        raise ModelError(f"{path}: model path is a folder, not a file") from None
    except OSError as exc:
        raise ModelError(f"{path}: cannot read model file: {exc.strerror or exc}") from None
    options = ort.SessionOptions()
    if threads:
        options.intra_op_num_threads = int(threads)
    options.inter_op_num_threads = 1
    options.log_severity_level = 3  # onnxruntime's warnings would break the one-line error rule
    try:
        session = ort.InferenceSession(data, sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own Fail/InvalidProtobuf/... types
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelError(f"{path}: not a loadable ONNX model ({reason})") from None
    text = session.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
    try:
        contract = parse_contract(text)
    except ModelError as exc:
        raise ModelError(f"{path}: {exc}") from None
    _validate(path, contract, session)
    return Generator(path=path, contract=contract, sha256=hashlib.sha256(data).hexdigest(), session=session)
