"""Training checkpoints: atomic writes, validated reads, RNG state capture.

A checkpoint is one ``torch.save`` dict:

================  ==============================================================================
key               value
================  ==============================================================================
``format``        :data:`CHECKPOINT_FORMAT` (``"surfacenet-checkpoint"``)
``generator``     generator ``state_dict`` (plain module, no DDP ``module.`` prefix)
``generator_ema`` ``state_dict`` of the generator's weight average (config ``ema_decay``), or
                  ``None``/absent; where present, exports use it (:func:`inference_weights`)
``ema_updates``   how many updates that average has had (its warm-up; 0 when absent)
``generator_config``  the dict given to ``networks.build_generator``
``discriminator`` discriminator ``state_dict`` or ``None`` (L_sup-only runs)
``discriminator_config``  the dict given to ``networks.build_discriminator`` or ``None``
``optimizers``    ``{"generator": ..., "discriminator": ...}`` optimizer state dicts
``schedulers``    the learning-rate schedule (a pure function of the step: ``schedule``,
                  ``base_lr`` per optimiser, ``total_steps``)
``step``          optimisation steps done
``rng``           ``{"python", "numpy", "torch", "cuda", "data"}`` generator states
``config``        the full training config (see :mod:`surfacenet_cli.training.config`)
``metrics``       the latest validation metrics (dict, may be empty)
``best``          the best validation score so far (rendering RMSE) or ``None``
``data``          summary of the training data (sources, weights, counts)
``wall_seconds``  training wall time accumulated over all sessions
================  ==============================================================================
"""

from __future__ import annotations

import os
import random
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import ModelError

__all__ = ["CHECKPOINT_FORMAT", "save_checkpoint", "load_checkpoint", "slim_checkpoint", "without_image_pooling",
           "with_unreached_taps_zeroed", "averaged_checkpoint", "inference_weights", "rng_state", "set_rng_state"]

CHECKPOINT_FORMAT = "surfacenet-checkpoint"


def save_checkpoint(state: dict[str, Any], path: str | Path) -> Path:
    """Write ``state`` to ``path`` atomically: a temp file in the same folder, then ``os.replace``.

    A reader (or a crash) never sees a half-written file; the previous file stays intact until the
    new one is complete.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {"format": CHECKPOINT_FORMAT, **state}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            torch.save(state, handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600 files; keep the usual permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def load_checkpoint(path: str | Path, *, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint; raises :class:`ModelError` naming the file if it is missing or not one."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: checkpoint not found")
    try:
        # The checkpoint holds RNG states (numpy arrays, python tuples) next to tensors.
        state = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # torch raises many types for corrupt/truncated files
        raise ModelError(f"{path}: cannot read checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or "generator" not in state or "generator_config" not in state:
        raise ModelError(f"{path}: not a surfacenet training checkpoint (no generator weights/config)")
    return state


def inference_weights(state: dict[str, Any]) -> dict[str, torch.Tensor]:
    """The generator weights to run: the weight average (``generator_ema``) where the checkpoint
    has one, else the trained weights (``generator``)."""
    ema = state.get("generator_ema")
    return ema if ema is not None else state["generator"]


def slim_checkpoint(state: dict[str, Any]) -> dict[str, Any]:
    """A copy of ``state`` without the optimizers' moment estimates, for committing to a repository.

    Adam's two moments per parameter triple a checkpoint's size. A slim checkpoint keeps both
    networks' weights, the step, RNG states, config and metrics, so ``surfacenet train --resume``
    continues the same schedule and data stream; only Adam restarts its moment estimates (the
    first steps after such a resume take bias-corrected, fresh-moment updates), so the weights
    differ slightly from an uninterrupted run. ``optimizers`` is ``None`` in the result.

    A weight average is folded in: ``generator`` becomes :func:`inference_weights` and
    ``generator_ema`` is dropped, so the slim checkpoint exports the same model at half the size
    and a resume continues from the average (a new average starts there).
    """
    slim = dict(state)
    slim["optimizers"] = None
    slim["generator"] = inference_weights(state)
    slim["generator_ema"] = None
    return slim


def rng_state(data_state: Any = None) -> dict[str, Any]:
    """Snapshot of the python, numpy, torch (CPU) and CUDA generators, plus the data stream's state."""
    return {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        "data": data_state,
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` captured (the data state is the caller's business)."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def without_image_pooling(state: dict[str, Any]) -> dict[str, Any]:
    """A slim copy of a training checkpoint whose generator has ASPP image pooling, without it.

    The generator's weights lose the pooling branch (:func:`.networks.aspp.drop_image_pooling`),
    its ``generator_config`` and the run config's ``generator`` get ``aspp_image_pooling: false``,
    and the optimizers are dropped (their moments no longer match the parameters); the
    discriminator, step, schedule and RNG carry over, so ``--resume`` continues the run.

    Raises:
        ModelError: the generator has no image-pooling branch.
    """
    from .networks.aspp import drop_image_pooling

    gen_config = dict(state["generator_config"])
    if not gen_config.get("aspp_image_pooling", True):
        raise ModelError("the checkpoint's generator has no ASPP image pooling to remove")
    out = slim_checkpoint(state)
    out["generator"] = drop_image_pooling(out["generator"], "aspp.0.", len(gen_config["aspp_rates"]))
    out["generator_config"] = {**gen_config, "aspp_image_pooling": False}
    config = dict(state.get("config") or {})
    config["generator"] = {**dict(config.get("generator") or {}), "aspp_image_pooling": False}
    out["config"] = config
    return out


def with_unreached_taps_zeroed(state: dict[str, Any]) -> tuple[dict[str, Any], list[int]]:
    """A slim copy of a training checkpoint whose ASPP branches that the training crop cannot reach
    keep only their centre tap (:func:`.networks.aspp.zero_unreached_taps`).

    The crop size comes from the run config. At that size the generator computes exactly what it
    did, so ``--resume`` continues the same run; the zeroed taps get no gradient there and stay
    zero.

    Returns:
        The checkpoint and the rates whose branches were changed (empty: nothing to change).
    """
    from .networks import zero_unreached_aspp_taps

    crop = int((state.get("config") or {}).get("crop_size", 256))
    out = slim_checkpoint(state)
    out["generator"], changed = zero_unreached_aspp_taps(out["generator"], state["generator_config"], crop)
    return out, changed


def averaged_checkpoint(states: list[dict[str, Any]]) -> dict[str, Any]:
    """A slim checkpoint whose generator weights are the mean of ``states``' (stochastic weight
    averaging over the tail of one run, Izmailov et al. 2018); of each state's
    :func:`inference_weights`.

    Floating-point tensors — weights and BatchNorm running statistics — are averaged in float64;
    integer ones (``num_batches_tracked``) come from the last state, as does everything else (the
    step, config, discriminator), so the result describes the last checkpoint with averaged
    generator weights. ``averaged_steps`` lists the steps that went in.

    Raises:
        ModelError: fewer than one state, or generators of different architectures.
    """
    from .networks import generator_config

    if not states:
        raise ModelError("nothing to average: no checkpoints given")
    # Resolved, so that a checkpoint written before a config field was added (it lacks the key,
    # which means the field's default) compares equal to a later one of the same architecture.
    try:
        configs = [generator_config(dict(s["generator_config"])).to_dict() for s in states]
    except ValueError as exc:
        raise ModelError(f"cannot average checkpoints: bad generator_config ({exc})") from None
    if any(c != configs[-1] for c in configs):
        raise ModelError("cannot average checkpoints of different generator architectures")
    weights = [inference_weights(s) for s in states]
    averaged = {}
    for key in weights[-1]:
        last = weights[-1][key]
        if last.is_floating_point():
            total = sum(w[key].double() for w in weights)
            averaged[key] = (total / len(states)).to(last.dtype)
        else:
            averaged[key] = last.clone()
    out = slim_checkpoint(states[-1])
    out["generator"] = averaged
    out["averaged_steps"] = [int(s.get("step", -1)) for s in states]
    return out
