"""The SurfaceNet training loop: builds a run's parts from its config, steps them, validates and
checkpoints.

The parts live in their own modules:

* :mod:`.stream` — the data (:class:`~.stream.DataStream`: labeled sources, procedural pool, real
  photos, rendering of the inputs);
* :mod:`.step` — one optimisation step (:class:`~.step.GanStep`: networks, optimisers, weight
  average, losses; the learning-rate schedule :func:`~.step.lr_factor`);
* :mod:`.validation` — the held-out set, its metrics and contact sheets;
* :mod:`.seeding` — the seeds that make every step a pure function of ``(seed, step, rank)``, so a
  run resumed from a checkpoint at step ``s`` sees exactly the batches an uninterrupted run sees
  and ends with the same weights (on CPU, with deterministic algorithms).

Library code: raises :mod:`surfacenet_cli.errors` types, never prints; progress and logs go through
the ``on_step`` callback and ``metrics.jsonl``.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from . import distributed as ddp
from .checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state, slim_checkpoint
from .seeding import derive_seed
from .step import GanStep
from .stream import Batch, DataStream, load_split
from .validation import (
    build_validation_set,
    evaluate_generator,
    predict_maps,
    snapshot_indices,
    validation_tiles,
    write_contact_sheet,
)

__all__ = ["StepReport", "TrainResult", "Trainer", "train", "with_refreshed_statistics"]


@dataclass(frozen=True)
class StepReport:
    """What one step did, for progress bars and logs.

    ``timings``: wall seconds of the step's parts (:data:`.step.TIMED_PARTS`) plus ``data`` (getting
    the batch), only when the run profiles (``Trainer.run(profile=True)``), else ``None``.
    """

    step: int
    total_steps: int
    losses: Mapping[str, float]
    lr: float
    seconds: float
    validation: Mapping[str, Any] | None = None
    checkpoint: str | None = None
    timings: Mapping[str, float] | None = None


@dataclass(frozen=True)
class TrainResult:
    """The end of a training session."""

    step: int
    interrupted: bool
    checkpoint: Path | None
    metrics: Mapping[str, Any]
    wall_seconds: float


class Trainer:
    """The loop of one training run around its data stream and its step.

    Args:
        config: a resolved training config (:func:`surfacenet_cli.training.config.load_config`).
        run_dir: where ``last.pt``, ``best.pt``, ``metrics.jsonl``, ``config.json`` and snapshots go.
        resume: a checkpoint to continue from (weights, optimisers, schedule, step, RNG); pass
            its own ``config`` (changed only where intended) to continue the run as it began.
        init_from: a checkpoint whose generator weights (its weight average where it has one) start
            this run (nothing else is taken).
        device: overrides ``config["device"]``.

    Attributes:
        gan: the :class:`~.step.GanStep` (networks, optimisers, weight average, losses).
        data: the :class:`~.stream.DataStream`.
        validation: the :class:`~.validation.ValidationSet` (rank 0, when configured) or ``None``.
        step: optimisation steps done.
    """

    def __init__(self, config: Mapping[str, Any], run_dir: str | Path, *, resume: str | Path | None = None,
                 init_from: str | Path | None = None, device: str | None = None):
        self.run_dir = Path(run_dir)
        state = load_checkpoint(resume) if resume is not None else None
        self.config = dict(config)
        if int(self.config["num_threads"]) > 0:
            torch.set_num_threads(int(self.config["num_threads"]))
        if self.config["deterministic"]:
            torch.use_deterministic_algorithms(True)
        local_rank = ddp.local_rank_from_env()
        self.device = ddp.resolve_device(device or self.config["device"], local_rank)
        self.dist = ddp.init_distributed(self.device)
        self.seed = int(self.config["seed"])

        self.gan = GanStep(self.config, device=self.device, dist=self.dist, state=state, state_path=resume,
                           init_from=init_from, last_checkpoint=self.run_dir / "last.pt")
        # "auto" resolved for this machine (GanStep's); the config keeps it, so a resume elsewhere resolves again.
        self.precision = self.gan.precision
        self.step = 0
        self.best: float | None = None
        self.metrics: dict[str, Any] = {}
        self.wall_seconds = 0.0
        if state is not None:
            self.step = int(state["step"])
            self.best = state.get("best")
            self.metrics = dict(state.get("metrics") or {})
            self.wall_seconds = float(state.get("wall_seconds", 0.0))
            set_rng_state(state["rng"])

        self.data = DataStream(self.config, rank=self.dist.rank, device=self.device)
        self.real_batch = int(self.config["real_batch_size"]) or int(self.config["batch_size"])
        self.validation = None
        if self.dist.is_main and int(self.config["validation"]["every"]) > 0 and self.config["validation"]["datasets"]:
            val = self.config["validation"]
            self.validation = build_validation_set(
                load_split(self.config), Path(self.config["data"]["root"]).expanduser(),
                datasets=list(val["datasets"]), size=int(val["size"]), device=self.device,
                lightings=list(val["lightings"]), seed=int(val["seed"]),
                max_items=int(val.get("max_items") or 0) or None)
        self._stop = False

    def request_stop(self) -> None:
        """Ask the loop to stop after the current step (signal handlers call this)."""
        self._stop = True

    # -------------------------------------------------------------------- the step, at self.step
    # Thin views of :attr:`gan` for callers that hold the trainer.

    @property
    def generator(self) -> nn.Module:
        return self.gan.generator

    @property
    def discriminator(self) -> nn.Module | None:
        return self.gan.discriminator

    @property
    def ema(self) -> nn.Module | None:
        return self.gan.ema

    @property
    def ema_updates(self) -> int:
        return self.gan.ema_updates

    @property
    def opt_g(self) -> torch.optim.Optimizer:
        return self.gan.opt_g

    @property
    def opt_d(self) -> torch.optim.Optimizer | None:
        return self.gan.opt_d

    def forward(self, batch: Batch, *, adversarial: bool | None = None) -> dict[str, torch.Tensor | None]:
        """:meth:`GanStep.forward` at the current step."""
        return self.gan.forward(batch, step=self.step, adversarial=adversarial)

    def discriminator_loss(self, batch: Batch, fwd: Mapping[str, torch.Tensor | None]) -> torch.Tensor:
        return self.gan.discriminator_loss(batch, fwd)

    def generator_terms(self, batch: Batch, fwd: Mapping[str, torch.Tensor | None]
                        ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """:meth:`GanStep.generator_terms` at the current step."""
        return self.gan.generator_terms(batch, fwd, step=self.step)

    def supervised_terms(self, batch: Batch, fwd: Mapping[str, torch.Tensor | None]) -> tuple[torch.Tensor, dict]:
        """:meth:`GanStep.supervised_terms` at the current step."""
        return self.gan.supervised_terms(batch, fwd, step=self.step)

    def train_step(self, batch: Batch, *, timings: dict[str, float] | None = None) -> dict[str, float]:
        """:meth:`GanStep.train_step` at the current step (which it does not advance)."""
        return self.gan.train_step(batch, step=self.step, timings=timings)

    def ema_decay_now(self) -> float:
        return self.gan.ema_decay_now()

    def inference_generator(self) -> nn.Module:
        """The generator that validation and exports use: the weight average when ``ema_decay`` > 0."""
        return self.gan.inference_generator()

    # -------------------------------------------------------------------- checkpoints

    def state_dict(self, *, refresh_statistics: bool = True) -> dict[str, Any]:
        """The checkpoint dict (see :mod:`surfacenet_cli.training.checkpoint`;
        ``refresh_statistics``: :meth:`GanStep.state_dict`)."""
        return {
            **self.gan.state_dict(refresh_statistics=refresh_statistics),
            "step": self.step,
            "rng": rng_state({"seed": self.seed, "rank_seeds": "derive_seed(seed, step, rank, stream)"}),
            "config": self.config,
            "metrics": self.metrics,
            "best": self.best,
            "data": self.data.summary(),
            "wall_seconds": self.wall_seconds,
        }

    def save(self, name: str = "last.pt", *, refresh_statistics: bool = True) -> Path | None:
        """Write ``run_dir/name`` atomically (rank 0 only; other ranks return ``None``)."""
        if not self.dist.is_main:
            return None
        return save_checkpoint(self.state_dict(refresh_statistics=refresh_statistics), self.run_dir / name)

    def save_weights(self) -> Path | None:
        """Write the slim weight snapshot ``run_dir/weights/step_N.pt`` (rank 0 only) and drop
        all but the newest ``checkpoint.weights_keep`` (0 = keep all), with any temp file a killed
        run left there."""
        if not self.dist.is_main:
            return None
        folder = self.run_dir / "weights"
        path = save_checkpoint(slim_checkpoint(self.state_dict()), folder / f"step_{self.step:07d}.pt")
        for stale in folder.glob(".step_*.tmp"):
            stale.unlink(missing_ok=True)
        keep = int(self.config["checkpoint"].get("weights_keep", 0))
        if keep > 0:
            for old in sorted(folder.glob("step_*.pt"))[:-keep]:
                old.unlink(missing_ok=True)
        return path

    # -------------------------------------------------------------------- the loop

    def run(self, *, stop_at: int | None = None, on_step: Callable[[StepReport], None] | None = None,
            profile: bool = False) -> TrainResult:
        """Train until ``config.steps`` (or ``stop_at``) steps are done, or a stop is requested.

        Writes ``last.pt`` every ``checkpoint.every`` steps and at the end (also when stopped),
        ``metrics.jsonl`` lines every ``log_every`` steps and after each validation. ``profile``
        times the parts of every step into :attr:`StepReport.timings` (on CUDA it synchronises
        between parts, so the steps get a little slower; the results do not change).
        """
        total = int(self.config["steps"])
        end = total if stop_at is None else min(total, int(stop_at))
        main = self.dist.is_main
        if main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            _write_json(self.run_dir / "config.json", self.config)
            _truncate_log(self.run_dir / "metrics.jsonl", self.step)
        log_every = max(1, int(self.config["log_every"]))
        ckpt_every = int(self.config["checkpoint"]["every"])
        weights_every = int(self.config["checkpoint"].get("weights_every", 0))
        val_every = int(self.config["validation"]["every"])
        batch_size = int(self.config["batch_size"])
        interrupted = False
        last_path: Path | None = None
        first_step = self.step
        session_start = time.perf_counter()
        batches = self.data.loader(self.step, end, batch_size, self.real_batch,
                                   int(self.config["data"].get("num_workers", 0)))
        try:
            while self.step < end:
                if ddp.any_flag(self._stop, self.dist, self.device):
                    interrupted = True
                    break
                t0 = time.perf_counter()
                batch = next(batches)
                data_seconds = time.perf_counter() - t0
                torch.manual_seed(derive_seed(self.seed, self.step, self.dist.rank, "torch"))
                lr = self.gan.set_lr(self.step)
                timings = None
                if profile:
                    timings = {"data": data_seconds}
                    losses = self.train_step(batch, timings=timings)
                else:
                    losses = self.train_step(batch)
                self.step += 1
                seconds = time.perf_counter() - t0
                self.wall_seconds += seconds
                validation = None
                if main and self.validation is not None and (self.step % val_every == 0 or self.step == total):
                    validation = self.validate()
                if main and weights_every > 0 and self.step % weights_every == 0:
                    self.save_weights()
                checkpoint = None
                if main and ckpt_every > 0 and self.step % ckpt_every == 0 and self.step != end:
                    # With validation on, a periodic checkpoint keeps the weight average's
                    # statistics of the last validation (at most validation.every steps old):
                    # re-estimating them over ema_bn_batches inputs every checkpoint costs more
                    # than the steps between checkpoints can spare. The final save refreshes.
                    last_path = self.save("last.pt", refresh_statistics=val_every <= 0 or self.validation is None)
                    checkpoint = str(last_path)
                if main and (self.step % log_every == 0 or validation is not None or self.step == end):
                    record = {"step": self.step, "lr": lr, "seconds": round(seconds, 4),
                              "data_seconds": round(data_seconds, 4), "crop": int(batch.image.shape[-1]),
                              "batch": int(batch.image.shape[0]), **losses}
                    if validation is not None:
                        record["validation"] = validation
                    _append_jsonl(self.run_dir / "metrics.jsonl", record)
                if on_step is not None and main:
                    on_step(StepReport(self.step, total, losses, lr, seconds, validation, checkpoint, timings))
        finally:
            batches.close()  # shuts loader workers down (also on errors)
        self.gan.broadcast_buffers()
        if main and (interrupted or self.step != first_step):
            last_path = self.save("last.pt")
        ddp.barrier(self.dist)
        return TrainResult(step=self.step, interrupted=interrupted, checkpoint=last_path, metrics=self.metrics,
                           wall_seconds=time.perf_counter() - session_start)

    # -------------------------------------------------------------------- validation

    @torch.no_grad()
    def validate(self) -> dict[str, Any]:
        """Paper metrics of the current generator (its weight average when ``ema_decay`` > 0) on the
        validation set; writes a contact sheet."""
        g = self.inference_generator()
        was_training = g.training
        g.eval()
        try:
            val = self.config["validation"]
            tile, overlap = validation_tiles(self.config, self.step)
            metrics = evaluate_generator(g, self.validation, device=self.device, precision=self.precision,
                                         batch_size=int(val["batch_size"]), tile=tile, overlap=overlap)
            idx = snapshot_indices(len(self.validation.names), int(val["snapshot_items"]))
            if idx:
                images, truth = self.validation.images[idx], self.validation.svbrdf[idx]
                light = None if self.validation.light is None else self.validation.light[idx]
                pred = predict_maps(g, images, light, device=self.device, precision=self.precision,
                                    batch_size=int(val["batch_size"]), tile=tile, overlap=overlap)
                try:
                    write_contact_sheet(self.run_dir / "snapshots" / f"step_{self.step:07d}.png",
                                        images, pred, truth)
                except OSError as exc:  # a lost snapshot must not end a long run
                    metrics["snapshot_error"] = str(exc)
        finally:
            g.train(was_training)
        self.metrics = metrics
        score = metrics.get("score")
        if score is not None and (self.best is None or score < self.best):
            self.best = float(score)
            if self.config["checkpoint"].get("keep_best", True):
                self.save("best.pt")
        return metrics

    def close(self) -> None:
        ddp.shutdown(self.dist)


# ------------------------------------------------------------------------------ files


def _write_json(path: Path, doc: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)


def _append_jsonl(path: Path, record: Mapping[str, Any]) -> None:
    with open(path, "a") as handle:
        handle.write(json.dumps(record, sort_keys=True) + "\n")


def _truncate_log(path: Path, step: int) -> None:
    """Drop log lines past ``step`` (written after the checkpoint a run resumes from)."""
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if int(json.loads(line).get("step", 0)) <= step:
                keep.append(line)
        except (json.JSONDecodeError, AttributeError, TypeError, ValueError):
            continue
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(f"{line}\n" for line in keep))
    os.replace(tmp, path)


def train(config: Mapping[str, Any], run_dir: str | Path, *, resume: str | Path | None = None,
          init_from: str | Path | None = None, device: str | None = None, stop_at: int | None = None,
          on_step: Callable[[StepReport], None] | None = None) -> TrainResult:
    """Build a :class:`Trainer` and run it (the library entry point of ``surfacenet train``)."""
    trainer = Trainer(config, run_dir, resume=resume, init_from=init_from, device=device)
    try:
        return trainer.run(stop_at=stop_at, on_step=on_step)
    finally:
        trainer.close()


def with_refreshed_statistics(checkpoint: str | Path, *, batches: int) -> dict[str, Any]:
    """A slim copy of ``checkpoint`` whose inference weights have BatchNorm statistics
    re-estimated on the generator inputs of its run's ``batches`` steps before its step.

    For a mean of weight snapshots (:func:`~.checkpoint.averaged_checkpoint`, whose statistics are
    the mean of the snapshots' own, not those of the mean weights): the run's config rebuilds its
    data stream, a function of the step, so the inputs are the ones the run trained on last, built
    as a step builds them (light channels, real photos on adversarial steps), and the statistics
    are computed as :meth:`GanStep.refresh_ema_statistics` does. The weights are unchanged.

    Raises:
        ModelError: an unreadable checkpoint. ValueError: ``batches`` < 1.
    """
    import tempfile

    from .config import DEFAULTS, merge, validate

    if batches < 1:
        raise ValueError(f"batches must be >= 1, got {batches}")
    state = load_checkpoint(checkpoint)
    config = validate(merge(DEFAULTS, state["config"]))
    config["validation"] = {**config["validation"], "every": 0}
    config["data"] = {**config["data"], "num_workers": 0}
    config["ema_bn_batches"] = int(batches)
    # The weights to keep become the average's starting point (a slim checkpoint has none).
    config["ema_decay"] = float(config["ema_decay"]) or 0.5
    source = slim_checkpoint(state)
    with tempfile.TemporaryDirectory(prefix="surfacenet-stats-") as tmp:
        slim_path = save_checkpoint(source, Path(tmp) / "source.pt")
        trainer = Trainer(config, Path(tmp) / "run", resume=slim_path)
        try:
            step = int(state["step"])
            batch_size = int(config["batch_size"])
            for s in range(max(0, step - batches), step):
                trainer.gan.remember_inputs(trainer.data.batch(s, batch_size, trainer.real_batch), step=s)
            out = slim_checkpoint(trainer.state_dict())
        finally:
            trainer.close()
    for key in ("averaged_steps", "config", "metrics", "best", "wall_seconds"):
        if key in state:
            out[key] = state[key]
    out["statistics_steps"] = [max(0, int(state["step"]) - batches), int(state["step"])]
    return out
