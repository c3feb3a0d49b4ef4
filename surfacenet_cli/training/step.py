"""What one optimisation step does: the networks, their optimisers, the weight average and the losses.

One step (paper, Sec. 3.3)::

    synthetic batch: maps Y (B,10,c,c) -> rendered photo x (on the device) -> G(x) = Ŷ
    real batch:      unlabeled photos r (Br,3,c,c)                          -> G(r) = Ŷr
    D step:  L_D = ℓ(D(Y), real) + ℓ(D([Ŷ, Ŷr]), fake)                 (fakes detached)
    G step:  L   = L_sup(Ŷ, Y) + α · ½ [ℓ(D(Ŷ), real) + ℓ(D(Ŷr), real)]

``ℓ`` is the log (paper) or least-squares GAN objective; real-photo outputs get only the
adversarial term, which is how the paper adapts the generator to real photos without labels.
Without the real stream the adversarial term is ``ℓ(D(Ŷ), real)`` alone; without the adversarial
term training is L_sup only and no discriminator is built.

:class:`GanStep` holds the parts and does the step; the loop around it (data, schedule cadence,
validation, checkpoints) is :class:`.trainer.Trainer`. The step number is an argument, not state:
it picks the adversarial warm-up and the rendering loss's random stream (:mod:`.seeding`).
"""

from __future__ import annotations

import collections
import copy
import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ..errors import InputError, ModelError
from . import distributed as ddp
from .checkpoint import inference_weights, load_checkpoint
from .networks.generator import with_light
from .seeding import derive_seed, step_generator
from .stream import Batch

__all__ = ["GanStep", "lr_factor", "native_bf16", "precision_ctx", "PRECISIONS", "resolve_precision", "TIMED_PARTS"]

# The parts :meth:`GanStep.train_step` times, in the order they run (d_update, adv_g only while
# the adversarial term is active; render_loss only with loss.rendering_weight > 0).
TIMED_PARTS = ("forward_g", "d_update", "sup_loss", "render_loss", "adv_g", "backward_g", "optim_g", "ema")


PRECISIONS = ("auto", "bf16", "fp32")


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` computes bfloat16 matrix products in hardware: a CUDA GPU that supports
    bf16, or a CPU with AMX or AVX-512 BF16. Elsewhere oneDNN emulates bf16, and a bf16 autocast
    step is slower than fp32 (measured: 15x on a 2-core AVX2 EPYC, compact generator at 128²)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type != "cpu":
        return False
    checks = [getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    if all(check is not None for check in checks):
        return any(check() for check in checks)
    try:  # a torch without those probes: the CPU's own flags (Linux)
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_precision(precision: str, device: torch.device) -> str:
    """``"bf16"`` or ``"fp32"`` for a config's ``precision``: ``"auto"`` is bf16 autocast where
    :func:`native_bf16` holds and fp32 elsewhere; the others are taken as they are."""
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; valid: {', '.join(PRECISIONS)}")
    if precision == "auto":
        return "bf16" if native_bf16(device) else "fp32"
    return precision


def precision_ctx(device: torch.device, precision: str):
    """Autocast to bfloat16 where ``precision`` resolves to bf16 (:func:`resolve_precision`), a
    no-op context otherwise."""
    return torch.autocast(device.type, dtype=torch.bfloat16,
                          enabled=resolve_precision(precision, device) == "bf16")


def _set_requires_grad(module: nn.Module, flag: bool) -> None:
    for p in module.parameters():
        p.requires_grad_(flag)


def lr_factor(step: int, schedule: Mapping[str, Any], total_steps: int) -> float:
    """Multiplier of the base learning rate at ``step`` (0-based).

    Linear warm-up from ~0 over ``warmup_steps``, then ``constant``, ``cosine`` (from 1 down to
    ``min_lr_ratio`` at ``total_steps``) or ``step`` (× ``gamma`` at each milestone).
    """
    warm = int(schedule.get("warmup_steps", 0))
    if warm > 0 and step < warm:
        return (step + 1) / warm
    kind = schedule.get("type", "constant")
    if kind == "constant":
        return 1.0
    if kind == "cosine":
        floor = float(schedule.get("min_lr_ratio", 0.0))
        span = max(1, total_steps - warm)
        t = min(1.0, max(0.0, (step - warm) / span))
        return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * t))
    if kind == "step":
        passed = sum(1 for m in schedule.get("milestones", []) if step >= int(m))
        return float(schedule.get("gamma", 0.1)) ** passed
    raise InputError(f"unknown schedule type {kind!r}; valid: constant, cosine, step")


class _NoClock:
    """The stopwatch when profiling is off: does nothing."""

    def lap(self, name: str) -> None:
        pass


_NO_CLOCK = _NoClock()


class _Clock(_NoClock):
    """Adds the wall seconds since the previous reading to ``timings[name]`` at each lap.

    On CUDA every reading synchronises first, so a part's kernels count in that part rather than
    in whichever later part first waits for them (which makes the profiled step a little slower).
    """

    def __init__(self, timings: dict[str, float], device: torch.device):
        self.timings = timings
        self.device = device if device.type == "cuda" else None
        self.last = self._now()

    def _now(self) -> float:
        if self.device is not None:
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def lap(self, name: str) -> None:
        now = self._now()
        self.timings[name] = self.timings.get(name, 0.0) + (now - self.last)
        self.last = now


class GanStep:
    """The generator, discriminator (when adversarial), their Adam optimisers, the generator's
    weight average and the loss config of one run, and the step that updates them.

    Args:
        config: a resolved training config (:func:`surfacenet_cli.training.config.load_config`).
        device: where the networks live.
        dist: the process group (:func:`distributed.init_distributed`); with several processes
            the networks are wrapped in ``DistributedDataParallel``.
        state: a checkpoint dict to resume from (weights, optimisers, weight average);
            ``state_path`` names it in errors.
        init_from: a checkpoint whose generator weights (its weight average where it has one)
            start the run (ignored when resuming). A checkpoint without encoder skips or light
            channels starts a generator with them (:func:`.networks.expand_state_dict`: same function at step 0).
        last_checkpoint: named in the divergence error as the checkpoint that still holds good weights.

    Networks are built from ``torch.manual_seed(derive_seed(seed, "init"))``, so a run's start is
    a function of its seed.
    """

    def __init__(self, config: Mapping[str, Any], *, device: torch.device, dist: ddp.DistInfo,
                 state: Mapping[str, Any] | None = None, state_path: str | Path | None = None,
                 init_from: str | Path | None = None, last_checkpoint: Path | None = None):
        from .networks import (
            build_discriminator,
            build_generator,
            expand_state_dict,
            generator_config,
            zero_unreached_aspp_taps,
        )

        self.config = config
        self.device = device
        self.dist = dist
        self.seed = int(config["seed"])
        self.precision = resolve_precision(config["precision"], device)
        self.loss = config["loss"]
        self.adversarial = bool(self.loss["adversarial"])
        self.last_checkpoint = last_checkpoint

        torch.manual_seed(derive_seed(self.seed, "init"))
        try:
            self.gen_config = generator_config(config["generator"]).to_dict()
            self.gen_config.pop("backbone_weights", None)
            generator = build_generator({**config["generator"]})
        except ValueError as exc:
            raise InputError(f"config generator: {exc}") from None
        self.disc_config = None
        discriminator = None
        if self.adversarial:
            try:
                discriminator = build_discriminator(config["discriminator"])
            except ValueError as exc:
                raise InputError(f"config discriminator: {exc}") from None
            self.disc_config = dict(discriminator.config)
        if init_from is None and state is None:
            # Taps the crop cannot reach only ever read padding (no gradient): left at their random
            # initial values they would add noise on capture tiles larger than the crop.
            zeroed, changed = zero_unreached_aspp_taps(generator.state_dict(), self.gen_config,
                                                       int(config["crop_size"]))
            if changed:
                generator.load_state_dict(zeroed)
        if init_from is not None and state is None:
            init = load_checkpoint(init_from)
            weights = inference_weights(init)
            if generator.grown_inputs or generator.light_inputs:
                # A generator without encoder skips or light channels starts this one exactly
                # (zero weights on the new inputs); anything else that differs fails the strict
                # load below.
                try:
                    weights = expand_state_dict(weights, generator)
                except ValueError:
                    pass
            try:
                generator.load_state_dict(weights)
            except RuntimeError as exc:
                raise ModelError(f"{init_from}: generator weights do not fit config generator ({exc})") from None
        # Channels-last is oneDNN's native layout: no reorder around every convolution on CPU.
        self.memory_format = torch.channels_last if config.get("channels_last") else torch.contiguous_format
        self.light_channels = generator.light_channels
        generator.to(device, memory_format=self.memory_format)
        if discriminator is not None:
            discriminator.to(device, memory_format=self.memory_format)

        opt = config["optimizer"]
        betas = tuple(float(b) for b in opt["betas"])
        self.opt_g = torch.optim.Adam(generator.parameters(), lr=float(opt["lr"]), betas=betas,
                                      weight_decay=float(opt["weight_decay"]))
        self.opt_d = None
        if discriminator is not None:
            d_lr = float(opt["d_lr"] if opt.get("d_lr") is not None else opt["lr"])
            self.opt_d = torch.optim.Adam(discriminator.parameters(), lr=d_lr, betas=betas,
                                          weight_decay=float(opt["weight_decay"]))
        # The learning rate is a pure function of the step (set before every step), so resuming
        # needs no scheduler state and the D schedule stays aligned while D is idle.
        self.base_lr = {"generator": float(opt["lr"])}
        if self.opt_d is not None:
            self.base_lr["discriminator"] = self.opt_d.param_groups[0]["lr"]
        lr_factor(0, config["schedule"], int(config["steps"]))  # validates the schedule type

        if state is not None:
            try:
                generator.load_state_dict(state["generator"])
                if discriminator is not None:
                    if state.get("discriminator") is None:
                        raise ModelError(f"{state_path}: checkpoint has no discriminator to resume")
                    discriminator.load_state_dict(state["discriminator"])
                # A slim checkpoint (checkpoint.slim_checkpoint) has no optimizer state: Adam
                # then starts fresh moment estimates, everything else resumes exactly.
                if state.get("optimizers") is not None:
                    self.opt_g.load_state_dict(state["optimizers"]["generator"])
                    if self.opt_d is not None:
                        self.opt_d.load_state_dict(state["optimizers"]["discriminator"])
            except (KeyError, RuntimeError, ValueError) as exc:
                raise ModelError(f"{state_path}: checkpoint does not match this run ({exc})") from None

        # The average starts from the run's starting weights, also when the resumed checkpoint has
        # none, so turning it on mid-run averages from there.
        self.ema_decay = float(config.get("ema_decay", 0.0))
        self.ema: nn.Module | None = None
        self.ema_updates = 0
        #: Generator inputs of the last ``ema_bn_batches`` steps (bf16: the first convolution
        #: sees them in bf16 under autocast anyway), for the average's BatchNorm statistics.
        self.ema_bn_batches = int(config.get("ema_bn_batches", 0))
        self.recent_inputs: collections.deque[torch.Tensor] = collections.deque(maxlen=max(1, self.ema_bn_batches))
        self._ema_bn_stale = False
        if self.ema_decay > 0:
            self.ema = copy.deepcopy(generator).eval().requires_grad_(False)
            if state is not None and state.get("generator_ema") is not None:
                try:
                    self.ema.load_state_dict(state["generator_ema"])
                except RuntimeError as exc:
                    raise ModelError(f"{state_path}: checkpoint's generator_ema does not fit ({exc})") from None
                self.ema_updates = int(state.get("ema_updates", 0))

        self.generator: nn.Module = generator
        self.discriminator: nn.Module | None = discriminator
        if dist.enabled:
            ids = [device.index] if device.type == "cuda" else None
            self.generator = nn.parallel.DistributedDataParallel(generator, device_ids=ids)
            if discriminator is not None:
                self.discriminator = nn.parallel.DistributedDataParallel(discriminator, device_ids=ids)

    # -------------------------------------------------------------------- parts of the step

    @property
    def adversarial_every(self) -> int:
        """The cadence ``k`` of the adversarial part (``loss.adversarial_every``)."""
        return int(self.loss.get("adversarial_every", 1))

    def adversarial_active(self, step: int) -> bool:
        """Whether step ``step`` (0-based) has the adversarial part: past ``loss.adversarial_start``
        and on its cadence (every ``loss.adversarial_every``-th step from the start)."""
        start = int(self.loss["adversarial_start"])
        return self.adversarial and step >= start and (step - start) % self.adversarial_every == 0

    def generator_inputs(self, batch: Batch, *, step: int,
                         adversarial: bool | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The generator's input for one batch, as :meth:`forward` builds it: ``(inputs, x_syn,
        x_real)``, the synthetic photos and (when the adversarial term is active at ``step``) the
        real ones in [-1, 1], concatenated and given their light channels, in the step's memory
        format."""
        if adversarial is None:
            adversarial = self.adversarial_active(step)
        b = batch.svbrdf.shape[0]
        x_syn = batch.image * 2.0 - 1.0
        x_real = batch.real * 2.0 - 1.0 if (adversarial and batch.real is not None) else None
        inputs = x_syn if x_real is None else torch.cat([x_syn, x_real])
        if self.light_channels:
            # The real photos' light is unknown (zeros); the discriminator sees the photos alone.
            light = batch.light if batch.light is not None else x_syn.new_zeros(
                (b, self.light_channels, *x_syn.shape[2:]))
            if x_real is not None:
                light = torch.cat([light, light.new_zeros((x_real.shape[0], *light.shape[1:]))])
            inputs = with_light(inputs, light, self.light_channels)
        return inputs.contiguous(memory_format=self.memory_format), x_syn, x_real

    def remember_inputs(self, batch: Batch, *, step: int) -> None:
        """Keep step ``step``'s generator input for the weight average's BatchNorm statistics, as a
        training step does (for re-estimating them on chosen batches; nothing is trained)."""
        if self.ema is None or self.ema_bn_batches <= 0:
            raise ValueError("remember_inputs needs a weight average (ema_decay > 0) and ema_bn_batches > 0")
        inputs, _, _ = self.generator_inputs(batch, step=step)
        self.recent_inputs.append(inputs.detach().to(torch.bfloat16))
        self._ema_bn_stale = True

    def forward(self, batch: Batch, *, step: int, adversarial: bool | None = None) -> dict[str, torch.Tensor | None]:
        """Generator outputs for one batch: ``pred`` (synthetic inputs), ``pred_real`` (real photos,
        or None), and the generator inputs ``x_syn`` / ``x_real`` in [-1, 1].

        The real photos go through the generator only when the adversarial term is active
        (``adversarial`` defaults to :meth:`adversarial_active` at ``step``). One pass over both
        streams, so that DDP reduces the gradients once per step.
        """
        b = batch.svbrdf.shape[0]
        inputs, x_syn, x_real = self.generator_inputs(batch, step=step, adversarial=adversarial)
        with precision_ctx(self.device, self.precision):
            out = self.generator(inputs).float()
        if self.ema is not None and self.ema_bn_batches > 0 and self.generator.training:
            self.recent_inputs.append(inputs.detach().to(torch.bfloat16))
        return {"pred": out[:b], "pred_real": out[b:] if x_real is not None else None, "x_syn": x_syn,
                "x_real": x_real}

    def discriminator_loss(self, batch: Batch, fwd: Mapping[str, torch.Tensor | None]) -> torch.Tensor:
        """``L_D``: GT maps are real, outputs for synthetic inputs and for real photos are fake."""
        from .losses import adversarial_loss

        objective = adversarial_loss(self.loss["gan"])
        pred, pred_real, x_syn, x_real = fwd["pred"], fwd["pred_real"], fwd["x_syn"], fwd["x_real"]
        fake_maps = pred.detach() if pred_real is None else torch.cat([pred.detach(), pred_real.detach()])
        fake_photo = x_syn if x_real is None else torch.cat([x_syn, x_real])
        with precision_ctx(self.device, self.precision):
            real_logits = self.discriminator(batch.svbrdf, x_syn)
            fake_logits = self.discriminator(fake_maps, fake_photo)
        return objective.discriminator(real_logits, fake_logits)

    def generator_terms(self, batch: Batch, fwd: Mapping[str, torch.Tensor | None], *, step: int,
                        clock: _NoClock = _NO_CLOCK) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``L_sup`` on the synthetic outputs and the adversarial term of each stream.

        Returns ``(l_sup, terms)``: ``terms`` has ``parts`` of L_sup (detached, per map) under
        ``sup_<map>``, and ``adv_syn`` / ``adv_real`` (with gradient) when they apply. Real-photo
        outputs get only the adversarial term. The discriminator's parameters get no gradient.
        """
        from .losses import adversarial_loss

        l_sup, terms = self.supervised_terms(batch, fwd, step=step, clock=clock)
        if self.discriminator is not None:
            objective = adversarial_loss(self.loss["gan"])
            d_plain = ddp.unwrap(self.discriminator)  # no gradient sync for D in the G step
            _set_requires_grad(d_plain, False)
            try:
                with precision_ctx(self.device, self.precision):
                    terms["adv_syn"] = objective.generator(d_plain(fwd["pred"], fwd["x_syn"]))
                    if fwd["pred_real"] is not None:
                        terms["adv_real"] = objective.generator(d_plain(fwd["pred_real"], fwd["x_real"]))
            finally:
                _set_requires_grad(d_plain, True)
            clock.lap("adv_g")
        return l_sup, terms

    def supervised_terms(self, batch: Batch, fwd: Mapping[str, torch.Tensor | None], *, step: int,
                         clock: _NoClock = _NO_CLOCK) -> tuple[torch.Tensor, dict]:
        """L_sup (plus the weighted rendering loss when configured) and its logged parts."""
        from .losses import rendering_loss, supervised_loss

        cfg = self.loss
        l_sup, parts = supervised_loss(fwd["pred"], batch.svbrdf, beta=float(cfg["beta"]),
                                       weights=cfg.get("map_weights"))
        terms = {f"sup_{k}": v for k, v in parts.items() if "/" not in k}
        clock.lap("sup_loss")
        weight = float(cfg.get("rendering_weight", 0.0))
        if weight > 0:
            from ..rendering.scenes import relighting_scenes

            # Its own stream per step and rank: resuming redraws the same scenes and window.
            g = step_generator(self.seed, step, self.dist.rank, "rendering-loss")
            pred, target = fwd["pred"], batch.svbrdf
            side = int(cfg.get("rendering_crop", 0))
            h, w = pred.shape[-2:]
            if 0 < side < min(h, w):
                y, x = (int(torch.randint(0, n - side + 1, (1,), generator=g)) for n in (h, w))
                pred, target = pred[..., y:y + side, x:x + side], target[..., y:y + side, x:x + side]
            scenes = [relighting_scenes(pred.shape[0], generator=g, device=self.device)
                      for _ in range(int(cfg.get("rendering_scenes", 2)))]
            l_render = rendering_loss(pred, target, scenes)
            terms["render"] = l_render.detach()
            l_sup = l_sup + weight * l_render
            clock.lap("render_loss")
        return l_sup, terms

    def train_step(self, batch: Batch, *, step: int, timings: dict[str, float] | None = None) -> dict[str, float]:
        """One D update, then one G update, on step ``step``'s ``batch``; returns the losses (floats).

        With a ``timings`` dict, adds the wall seconds of each part (:data:`TIMED_PARTS`; the
        total-loss sum and finite check count in ``backward_g``, zeroing G's gradients in
        ``optim_g``) to it, synchronising CUDA at each reading. ``None`` (the default) times nothing.
        """
        clock = _NO_CLOCK if timings is None else _Clock(timings, self.device)
        use_adv = self.adversarial_active(step)
        self.generator.train()
        fwd = self.forward(batch, step=step, adversarial=use_adv)
        clock.lap("forward_g")
        losses: dict[str, float] = {}
        if use_adv:
            self.discriminator.train()
            self.opt_d.zero_grad(set_to_none=True)
            d_loss = self.discriminator_loss(batch, fwd)
            self._check_finite("L_D", d_loss, step)
            d_loss.backward()
            self._clip(self.discriminator)
            self.opt_d.step()
            losses["d"] = float(d_loss.detach())
            clock.lap("d_update")
        self.opt_g.zero_grad(set_to_none=True)
        clock.lap("optim_g")
        if use_adv:
            l_sup, terms = self.generator_terms(batch, fwd, step=step, clock=clock)
        else:
            l_sup, terms = self.supervised_terms(batch, fwd, step=step, clock=clock)
        streams = [terms[k] for k in ("adv_syn", "adv_real") if k in terms]
        # L = L_sup + α·k · mean over streams (a stream's term is ℓ(D(G(x)), real)) on the steps
        # of a cadence k (loss.adversarial_every): the term's mean weight per step stays α.
        adv = torch.stack(streams).mean() if streams else l_sup.new_zeros(())
        total = l_sup + float(self.loss["alpha"]) * self.adversarial_every * adv
        self._check_finite("L", total, step)
        total.backward()
        clock.lap("backward_g")
        self._clip(self.generator)
        self.opt_g.step()
        clock.lap("optim_g")
        self._update_ema()
        clock.lap("ema")
        losses["sup"] = float(l_sup.detach())
        losses.update({k: float(v.detach()) for k, v in terms.items()})
        if streams:
            losses["adv"] = float(adv.detach())
        losses["total"] = float(total.detach())
        return losses

    def set_lr(self, step: int) -> float:
        """Set both optimisers' learning rates for ``step``; returns the generator's."""
        factor = lr_factor(step, self.config["schedule"], int(self.config["steps"]))
        for group in self.opt_g.param_groups:
            group["lr"] = self.base_lr["generator"] * factor
        if self.opt_d is not None:
            for group in self.opt_d.param_groups:
                group["lr"] = self.base_lr["discriminator"] * factor
        return self.base_lr["generator"] * factor

    def _clip(self, module: nn.Module | None) -> None:
        clip = float(self.config["optimizer"].get("grad_clip") or 0.0)
        if clip > 0 and module is not None:
            nn.utils.clip_grad_norm_(module.parameters(), clip)

    def _check_finite(self, name: str, value: torch.Tensor, step: int) -> None:
        # Before any update, so that no checkpoint ever holds the diverged weights.
        if not bool(torch.isfinite(value.detach())):
            where = "" if self.last_checkpoint is None else f"; {self.last_checkpoint} holds the last checkpoint"
            raise ModelError(f"training diverged at step {step + 1}: {name} is {float(value.detach())}"
                             f"{where} (try a lower optimizer.lr)")

    # -------------------------------------------------------------------- weight average

    def ema_decay_now(self) -> float:
        """The decay of the next update: ``min(ema_decay, (1 + n) / (10 + n))`` after ``n``
        updates, so that a young average is not dominated by the weights it started from (for a
        run from scratch, random ones)."""
        n = self.ema_updates
        return min(self.ema_decay, (1.0 + n) / (10.0 + n))

    @torch.no_grad()
    def _update_ema(self) -> None:
        """ema <- decay * ema + (1 - decay) * weights (:meth:`ema_decay_now`); buffers (BatchNorm
        statistics) are copied."""
        if self.ema is None:
            return
        g = ddp.unwrap(self.generator)
        decay = self.ema_decay_now()
        for e, p in zip(self.ema.parameters(), g.parameters(), strict=True):
            e.lerp_(p.detach(), 1.0 - decay)
        if self.ema_bn_batches > 0:
            self._ema_bn_stale = True
        else:
            for e, b in zip(self.ema.buffers(), g.buffers(), strict=True):
                e.copy_(b)
        self.ema_updates += 1

    @torch.no_grad()
    def refresh_ema_statistics(self) -> bool:
        """Re-estimate the weight average's BatchNorm statistics for its own weights (``ema_bn_batches``).

        The trained network's running statistics belong to its current weights and, at momentum
        0.1, to its last ~10 batches; under averaged weights the activations have other
        statistics, and validation and exports of the average with copied ones were measurably
        worse (docs/training-log.md, session 7). This resets them and runs the average in training
        mode over the remembered inputs of the last steps, each batch weighted equally (momentum
        ``None``, as ``torch.optim.swa_utils.update_bn``), under the step's precision, leaving
        every random stream untouched. Returns whether it ran (it does only when the statistics
        are stale and inputs are remembered, e.g. not right after resuming, where the
        checkpoint's refreshed statistics stand).
        """
        if self.ema is None or self.ema_bn_batches <= 0 or not self._ema_bn_stale or not self.recent_inputs:
            return False
        norms = [m for m in self.ema.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
        momenta = [m.momentum for m in norms]
        for m in norms:
            m.reset_running_stats()
            m.momentum = None
        devices = []
        if self.device.type == "cuda":
            devices = [self.device.index if self.device.index is not None else torch.cuda.current_device()]
        with torch.random.fork_rng(devices=devices, enabled=True):
            self.ema.train()
            try:
                for inputs in self.recent_inputs:
                    with precision_ctx(self.device, self.precision):
                        self.ema(inputs.to(torch.float32))
            finally:
                self.ema.eval()
                for m, momentum in zip(norms, momenta, strict=True):
                    m.momentum = momentum
        self._ema_bn_stale = False
        return True

    def inference_generator(self) -> nn.Module:
        """The generator that validation and exports use: the weight average when ``ema_decay`` > 0
        (its BatchNorm statistics refreshed first, :meth:`refresh_ema_statistics`)."""
        if self.ema is not None:
            self.refresh_ema_statistics()
            return self.ema
        return ddp.unwrap(self.generator)

    # -------------------------------------------------------------------- checkpoints

    def state_dict(self, *, refresh_statistics: bool = True) -> dict[str, Any]:
        """The networks', optimisers', weight average's and schedule's part of a checkpoint
        (:mod:`surfacenet_cli.training.checkpoint`; the loop adds step, RNG, config, metrics).

        ``refresh_statistics=False`` stores the weight average with the BatchNorm statistics of
        its last refresh (:meth:`refresh_ema_statistics`) instead of refreshing them first."""
        g = ddp.unwrap(self.generator)
        d = ddp.unwrap(self.discriminator) if self.discriminator is not None else None
        if refresh_statistics:
            self.refresh_ema_statistics()
        return {
            "generator": g.state_dict(),
            "generator_ema": None if self.ema is None else self.ema.state_dict(),
            "ema_updates": self.ema_updates,
            "generator_config": self.gen_config,
            "discriminator": None if d is None else d.state_dict(),
            "discriminator_config": self.disc_config,
            "optimizers": {"generator": self.opt_g.state_dict(),
                           "discriminator": None if self.opt_d is None else self.opt_d.state_dict()},
            "schedulers": {"type": "lr_factor", "schedule": dict(self.config["schedule"]),
                           "base_lr": dict(self.base_lr), "total_steps": int(self.config["steps"])},
        }

    def broadcast_buffers(self) -> None:
        """Give every rank rank 0's buffers (BatchNorm statistics are not reduced by DDP)."""
        for module in (self.generator, self.discriminator):
            if module is not None:
                ddp.broadcast_buffers(module, self.dist)
