"""The SurfaceNet training loop: GAN with a supervised loss and unlabeled real photos.

One optimisation step (paper, Sec. 3.3)::

    synthetic batch: maps Y (B,10,c,c) -> rendered photo x (on the device) -> G(x) = Ŷ
    real batch:      unlabeled photos r (Br,3,c,c)                          -> G(r) = Ŷr
    D step:  L_D = ℓ(D(Y), real) + ℓ(D([Ŷ, Ŷr]), fake)                 (fakes detached)
    G step:  L   = L_sup(Ŷ, Y) + α · ½ [ℓ(D(Ŷ), real) + ℓ(D(Ŷr), real)]

``ℓ`` is the log (paper) or least-squares GAN objective; real-photo outputs get only the
adversarial term, which is how the paper adapts the generator to real photos without labels.
Without the real stream the adversarial term is ``ℓ(D(Ŷ), real)`` alone; without the adversarial
term training is L_sup only and no discriminator is built.

Determinism and resuming
------------------------
Every random draw of step ``s`` on rank ``k`` comes from generators seeded by
``derive_seed(seed, s, k, stream)``: which source and material each sample comes from, its crop
and augmentation, its scene and camera, the real photos, and torch's global RNG (dropout). The
procedural material pool is a pure function of ``(seed, k, s)`` too. So the data stream needs no
iterator state: a run resumed from a checkpoint at step ``s`` sees exactly the batches an
uninterrupted run sees, and ends with the same weights (on CPU, with deterministic algorithms).

Library code: raises :mod:`surfacenet_cli.errors` types, never prints; progress and logs go through
the ``on_step`` callback and ``metrics.jsonl``.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..conventions import CHANNEL_SLICES
from ..errors import DatasetError, InputError, ModelError
from . import distributed as ddp
from .checkpoint import inference_weights, load_checkpoint, rng_state, save_checkpoint, set_rng_state

__all__ = [
    "derive_seed",
    "step_generator",
    "MaterialBank",
    "ProceduralPool",
    "DataStream",
    "Batch",
    "lr_factor",
    "StepReport",
    "ValidationSet",
    "build_validation_set",
    "evaluate_generator",
    "snapshot_indices",
    "write_contact_sheet",
    "TrainResult",
    "Trainer",
    "train",
]


# ------------------------------------------------------------------------------ seeding


def derive_seed(*parts: Any) -> int:
    """A 63-bit seed from any hashable parts (stable across processes and Python versions)."""
    digest = hashlib.blake2b(repr(parts).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & ((1 << 63) - 1)


def step_generator(seed: int, step: int, rank: int, stream: str) -> torch.Generator:
    """A CPU ``torch.Generator`` for one random stream of one step on one rank."""
    g = torch.Generator()
    g.manual_seed(derive_seed(seed, step, rank, stream))
    return g


def _randint(g: torch.Generator, high: int) -> int:
    """Uniform integer in [0, high)."""
    return int(torch.randint(high, (), generator=g)) if high > 1 else 0


_BIG = 2**62


# ------------------------------------------------------------------------------ data sources


class ProceduralPool:
    """A pool of procedural materials refreshed gradually, as a pure function of the step.

    Refresh event ``e = 1, 2, ...`` happens at step ``e · refresh_every`` and regenerates slot
    ``(e - 1) mod pool_size``; slot ``j``'s content at any step is determined by
    ``(seed, rank, j, generation)``, so a resumed run rebuilds exactly the pool it had. Materials
    come from :class:`datasets.ProceduralDataset` (which can also keep them in ``cache_dir``).
    """

    def __init__(self, seed: int, rank: int, *, pool_size: int, resolution: int, refresh_every: int,
                 crop_size: int, families: Sequence[str] | None = None, cache_dir: str | None = None):
        from .datasets import ProceduralDataset

        if pool_size < 1 or refresh_every < 0:
            raise InputError("procedural source needs pool_size >= 1 and refresh_every >= 0")
        try:
            self.maker = ProceduralDataset(size=resolution, crop_size=min(crop_size, resolution),
                                           families=families, cache_dir=cache_dir, image="none")
        except ValueError as exc:
            raise InputError(f"procedural source: {exc}") from None
        self.seed, self.rank = seed, rank
        self.pool_size, self.refresh_every = pool_size, refresh_every
        self.slots: list[torch.Tensor | None] = [None] * pool_size
        self.generations = [-1] * pool_size
        self.names = [""] * pool_size
        self.generated = 0  # materials made so far (for speed reports)

    def generation(self, slot: int, step: int) -> int:
        if self.refresh_every <= 0:
            return 0
        events = step // self.refresh_every
        return 0 if events < slot + 1 else (events - slot - 1) // self.pool_size + 1

    def advance(self, step: int) -> None:
        """Bring every slot to its content at ``step``."""
        for slot in range(self.pool_size):
            gen = self.generation(slot, step)
            if self.generations[slot] != gen:
                mseed = derive_seed(self.seed, self.rank, "procedural", slot, gen) % (2**31)
                self.slots[slot] = self.maker.material(mseed).to(torch.float16)
                self.names[slot] = f"procedural_{mseed}"
                self.generations[slot] = gen
                self.generated += 1

    def __len__(self) -> int:
        return self.pool_size

    def maps(self, index: int) -> torch.Tensor:
        return self.slots[index]


class MaterialBank:
    """Ground-truth materials kept in memory (by :class:`datasets.MaterialDataset`)."""

    def __init__(self, name: str, dataset: Any):
        self.name = name
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset.maps)

    def maps(self, index: int) -> torch.Tensor:
        return self.dataset.maps[index]

    @property
    def names(self) -> list[str]:
        return self.dataset.names


def _resolve(root: Path, path: str | os.PathLike) -> Path:
    p = Path(path).expanduser()
    return p if p.is_absolute() else root / p


def _load_split(config: Mapping[str, Any]) -> dict[str, Any] | None:
    split_file = config["data"].get("split_file")
    if not split_file:
        return None
    path = Path(split_file)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: split file not found (set data.split_file=null to train without one)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: cannot read split file ({exc})") from None
    if not isinstance(doc, dict):
        raise InputError(f"{path}: a split file must hold a JSON object")
    return doc


def _train_names(spec: Mapping[str, Any], split: Mapping[str, Any] | None) -> tuple[list[str] | None, set[str]]:
    """Names to keep (None = all) and names to drop for one labeled source."""
    key = spec.get("split")
    include = spec.get("include")
    exclude = set(spec.get("exclude", []))
    if split is not None and key:
        exclude |= set(split.get("validation", {}).get(key, []))
        if include is None and key in split.get("train", {}):
            include = list(split["train"][key])
    return (None if include is None else [n for n in include if n not in exclude]), exclude


def _load_bank(spec: Mapping[str, Any], root: Path, split: Mapping[str, Any] | None, crop: int) -> MaterialBank:
    from .datasets import MaterialDataset
    from .materials import load_materials

    path = _resolve(root, spec["path"])
    include, exclude = _train_names(spec, split)
    max_size = int(spec.get("max_size", max(2 * crop, 512)))
    materials, _ = load_materials(path, names=include, max_size=max_size, on_skip=lambda message: None)
    materials = [m for m in materials if m.name not in exclude]
    if not materials:
        raise DatasetError(f"{path}: no training materials left after the split")
    dataset = MaterialDataset(materials, crop_size=crop, image="none")
    return MaterialBank(f"{spec['type']}:{path}", dataset)


def _load_photos(folders: Sequence[Mapping[str, Any]], root: Path, split: Mapping[str, Any] | None,
                 crop: int, seed: int) -> Any:
    """The unlabeled real photos (``datasets.RealPhotoDataset``), minus the split's ``real_holdout``."""
    from .datasets import RealPhotoDataset, list_images

    holdout = {Path(p) for p in (split or {}).get("real_holdout", [])}
    files: list[Path] = []
    for spec in folders:
        base = _resolve(root, spec["path"])
        for file in list_images(base):
            rel = {file.relative_to(parent) for parent in (base, base.parent) if file.is_relative_to(parent)}
            if not holdout & rel:
                files.append(file)
    if not files:
        raise DatasetError("no real photos found in data.real_photos (or set loss.real_stream=false)")
    # Items are addressed by a huge random index: item i is a fixed function of (seed, i), so a
    # per-step random index makes the stream deterministic and resumable.
    return RealPhotoDataset(files, crop_size=crop, seed=seed, samples_per_epoch=_BIG, on_skip=lambda message: None)


@dataclass
class Batch:
    """One step's data on the device.

    Attributes:
        svbrdf: ``(B, 10, c, c)`` ground-truth maps in the conventions.
        image: ``(B, 3, c, c)`` rendered photos, sRGB in [0, 1].
        real: ``(Br, 3, c, c)`` unlabeled real photos, sRGB in [0, 1], or ``None``.
        names: the material name of each synthetic sample.
    """

    svbrdf: torch.Tensor
    image: torch.Tensor
    real: torch.Tensor | None
    names: list[str] = field(default_factory=list)


class DataStream:
    """The training data: a weighted mix of labeled sources and a stream of real photos.

    ``batch(step)`` is a pure function of ``(seed, rank, step)`` (see the module docstring):
    each sample picks a source by weight and a material uniformly, then a random window, flips
    and quarter turns (:func:`datasets.augment`); the batch is rendered on the device under random
    scenes (:func:`datasets.render_inputs`).
    """

    def __init__(self, config: Mapping[str, Any], *, rank: int, device: torch.device):
        self.config = config
        self.rank = rank
        self.device = device
        self.seed = int(config["seed"])
        data = config["data"]
        root = Path(data["root"]).expanduser()
        split = _load_split(config)
        crop = int(config["crop_size"])
        self.crop = crop
        self.sources: list[MaterialBank | ProceduralPool] = []
        weights = []
        for spec in data["sources"]:
            weight = float(spec.get("weight", 1.0))
            if weight <= 0:
                continue
            if spec["type"] == "procedural":
                source: MaterialBank | ProceduralPool = ProceduralPool(
                    self.seed, rank, pool_size=int(spec.get("pool_size", 64)),
                    resolution=int(spec.get("resolution", max(crop, 256))),
                    refresh_every=int(spec.get("refresh_every", 1)), crop_size=crop,
                    families=spec.get("families"), cache_dir=spec.get("cache_dir"),
                )
            else:
                source = _load_bank(spec, root, split, crop)
            self.sources.append(source)
            weights.append(weight)
        self.weights = torch.tensor(weights, dtype=torch.float64)
        real_on = bool(config["loss"]["adversarial"]) and bool(config["loss"]["real_stream"])
        self.photos = None
        if real_on and data["real_photos"]:
            self.photos = _load_photos(data["real_photos"], root, split, crop, derive_seed(self.seed, rank, "real"))
        aug = data.get("augment", {})
        self.flips, self.rotations = bool(aug.get("flip", True)), bool(aug.get("rotate", True))
        self.scale_range = tuple(float(v) for v in aug.get("scale_range", (1.0, 1.0)))
        self.albedo_gain = tuple(float(v) for v in aug.get("albedo_gain", (1.0, 1.0)))
        self.albedo_saturation = tuple(float(v) for v in aug.get("albedo_saturation", (1.0, 1.0)))
        self.swap_normals = float(aug.get("swap_normals", 0.0))
        self.flat_normals = float(aug.get("flat_normals", 0.0))
        self.scenes = dict(data.get("scenes", {}))

    def summary(self) -> dict[str, Any]:
        """What the stream draws from (goes into checkpoints and exported models)."""
        out = []
        for source, weight in zip(self.sources, self.weights.tolist(), strict=True):
            if isinstance(source, ProceduralPool):
                out.append({"type": "procedural", "weight": weight, "pool_size": source.pool_size})
            else:
                out.append({"type": source.name, "weight": weight, "materials": len(source)})
        return {"sources": out, "real_photos": 0 if self.photos is None else len(self.photos.images)}

    def materials(self, step: int, batch_size: int, real_batch_size: int) -> dict[str, Any]:
        """The CPU part of step ``step``'s batch: augmented maps and real-photo crops (no rendering).

        Returns ``{"step", "svbrdf": (B, 10, c, c), "real": (Br, 3, c, c) or None, "names"}``,
        a pure function of ``(seed, rank, step)`` (safe to compute in loader workers).
        """
        for source in self.sources:
            if isinstance(source, ProceduralPool):
                source.advance(step)
        g = step_generator(self.seed, step, self.rank, "data")
        picks = torch.multinomial(self.weights, batch_size, replacement=True, generator=g).tolist()
        samples, names = [], []
        for i in picks:
            maps, name = self._sample(i, g)
            samples.append(maps)
            names.append(name)
        if self.swap_normals > 0 or self.flat_normals > 0:
            samples, names = self._remix_normals(samples, names, step)
        real = None
        if self.photos is not None and real_batch_size > 0:
            rg = step_generator(self.seed, step, self.rank, "real")
            real = torch.stack([self.photos[int(torch.randint(_BIG, (), generator=rg))]["image"]
                                for _ in range(real_batch_size)])
        return {"step": step, "svbrdf": torch.stack(samples), "real": real, "names": names}

    def _sample(self, source_index: int, g: torch.Generator) -> tuple[torch.Tensor, str]:
        """One augmented ``(10, c, c)`` crop of a material drawn uniformly from a source, and its name."""
        from .datasets import augment

        source = self.sources[source_index]
        k = _randint(g, len(source))
        maps, _ = augment(source.maps(k).float(), crop_size=self.crop, generator=g,
                          scale_range=self.scale_range, flips=self.flips, rotations=self.rotations,
                          albedo_gain=self.albedo_gain, albedo_saturation=self.albedo_saturation)
        return maps, source.names[k]

    def _remix_normals(self, samples: list[torch.Tensor], names: list[str],
                       step: int) -> tuple[list[torch.Tensor], list[str]]:
        """Flatten (``flat_normals``) or swap for another material's (``swap_normals``) the normals
        of a random share of the samples (:func:`datasets.with_normals`). Draws come from their own
        stream, so turning this on leaves every other draw of the step unchanged."""
        from .datasets import with_normals

        g = step_generator(self.seed, step, self.rank, "normals")
        out_samples, out_names = [], []
        for maps, name in zip(samples, names, strict=True):
            u = float(torch.rand((), generator=g))
            if u < self.flat_normals:
                maps, name = with_normals(maps, None), f"{name}+flat"
            elif u < self.flat_normals + self.swap_normals:
                i = int(torch.multinomial(self.weights, 1, generator=g))
                donor, donor_name = self._sample(i, g)
                maps = with_normals(maps, donor[CHANNEL_SLICES["normal"]])
                name = f"{name}+normals:{donor_name}"
            out_samples.append(maps)
            out_names.append(name)
        return out_samples, out_names

    def render(self, part: dict[str, Any]) -> dict[str, Any]:
        """Add the rendered photos (``image``) to a :meth:`materials` part, on its tensors' device."""
        g = step_generator(self.seed, part["step"], self.rank, "scene")
        return {**part, "image": _render_inputs(part["svbrdf"], g, self.scenes)}

    def finish(self, part: Mapping[str, Any]) -> Batch:
        """Move :meth:`materials`' output to the device and render its photos there (unless a
        loader worker already rendered them on the CPU)."""
        svbrdf = part["svbrdf"].to(self.device, non_blocking=True)
        if part.get("image") is not None:
            image = part["image"].to(self.device, non_blocking=True)
        else:
            image = self.render({**part, "svbrdf": svbrdf})["image"]
        real = None if part["real"] is None else part["real"].to(self.device, non_blocking=True)
        return Batch(svbrdf=svbrdf, image=image, real=real, names=list(part["names"]))

    def batch(self, step: int, batch_size: int, real_batch_size: int) -> Batch:
        """Step ``step``'s batch on the device (see the class docstring)."""
        return self.finish(self.materials(step, batch_size, real_batch_size))

    def loader(self, start: int, end: int, batch_size: int, real_batch_size: int,
               workers: int) -> Iterator[Batch]:
        """Batches of steps ``start .. end - 1`` in order.

        ``workers`` > 0 prepares the CPU part in that many loader processes: for a GPU the maps and
        crops (rendering stays on the GPU); for CPU training also the rendering, so that one worker
        overlaps the next batch with the current step (worth it with a free core: ``--threads 1``
        plus one worker on two cores). The batches are the same with or without workers."""
        if workers <= 0:
            for step in range(start, end):
                yield self.batch(step, batch_size, real_batch_size)
            return
        from torch.utils.data import DataLoader

        steps = _Steps(self, start, end, batch_size, real_batch_size, render=self.device.type == "cpu")
        loader = DataLoader(steps, batch_size=None, shuffle=False, num_workers=workers,
                            pin_memory=self.device.type == "cuda", prefetch_factor=2,
                            worker_init_fn=_ignore_stop_signals)
        for part in loader:
            yield self.finish(part)


def _ignore_stop_signals(worker_id: int) -> None:
    # Ctrl-C reaches the whole process group: the main process stops the run cleanly and ends
    # its workers; a worker dying of the signal first would break the batch it is making.
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


class _Steps(torch.utils.data.Dataset):
    """Steps ``start .. end - 1`` as a map-style dataset of :meth:`DataStream.materials` parts."""

    def __init__(self, stream: DataStream, start: int, end: int, batch_size: int, real_batch_size: int,
                 render: bool):
        self.stream, self.start, self.end = stream, start, end
        self.batch_size, self.real_batch_size, self.render = batch_size, real_batch_size, render

    def __len__(self) -> int:
        return max(0, self.end - self.start)

    def __getitem__(self, index: int) -> dict[str, Any]:
        part = self.stream.materials(self.start + index, self.batch_size, self.real_batch_size)
        return self.stream.render(part) if self.render else part


def _render_inputs(svbrdf: torch.Tensor, g: torch.Generator, scenes: Mapping[str, Any]) -> torch.Tensor:
    """Rendered training photos for a batch of maps, on their device (sRGB in [0, 1]).

    Flash-lit and naturally lit items are rendered in two calls of :func:`datasets.render_inputs`:
    a mixed batch pads every item's light list to the natural scenes' many lights, which costs
    about ten times a flash render for the flash items too.
    """
    from .datasets import render_inputs

    options = dict(scenes)
    fraction = float(options.pop("natural_fraction", 0.0))
    natural = torch.rand(svbrdf.shape[0], generator=g) < fraction
    out = torch.empty(svbrdf.shape[0], 3, *svbrdf.shape[2:], device=svbrdf.device)
    with torch.no_grad(), torch.autocast(svbrdf.device.type, enabled=False):
        for mask, share in ((~natural, 0.0), (natural, 1.0)):
            if bool(mask.any()):
                idx = mask.nonzero().flatten().to(svbrdf.device)
                photo = render_inputs(svbrdf[idx], generator=g, natural_fraction=share, **options)
                out[idx] = photo.float().clamp(0.0, 1.0)
    return out


# ------------------------------------------------------------------------------ schedule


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


# ------------------------------------------------------------------------------ reports


@dataclass(frozen=True)
class StepReport:
    """What one step did, for progress bars and logs."""

    step: int
    total_steps: int
    losses: Mapping[str, float]
    lr: float
    seconds: float
    validation: Mapping[str, Any] | None = None
    checkpoint: str | None = None


@dataclass(frozen=True)
class TrainResult:
    """The end of a training session."""

    step: int
    interrupted: bool
    checkpoint: Path | None
    metrics: Mapping[str, Any]
    wall_seconds: float


# ------------------------------------------------------------------------------ the trainer


def _precision_ctx(device: torch.device, precision: str):
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")


def _set_requires_grad(module: nn.Module, flag: bool) -> None:
    for p in module.parameters():
        p.requires_grad_(flag)


class Trainer:
    """Holds the models, optimisers and data of one training run.

    Args:
        config: a resolved training config (:func:`surfacenet_cli.training.config.load_config`).
        run_dir: where ``last.pt``, ``best.pt``, ``metrics.jsonl``, ``config.json`` and snapshots go.
        resume: a checkpoint to continue from (weights, optimisers, schedule, step, RNG); pass
            its own ``config`` (changed only where intended) to continue the run as it began.
        init_from: a checkpoint whose generator weights (its weight average where it has one) start
            this run (nothing else is taken).
        device: overrides ``config["device"]``.
    """

    def __init__(self, config: Mapping[str, Any], run_dir: str | Path, *, resume: str | Path | None = None,
                 init_from: str | Path | None = None, device: str | None = None):
        from .networks import build_discriminator, build_generator, generator_config, zero_unreached_aspp_taps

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
        self.precision = self.config["precision"]
        loss = self.config["loss"]
        self.adversarial = bool(loss["adversarial"])

        torch.manual_seed(derive_seed(self.seed, "init"))
        try:
            self.gen_config = generator_config(self.config["generator"]).to_dict()
            self.gen_config.pop("backbone_weights", None)
            generator = build_generator({**self.config["generator"]})
        except ValueError as exc:
            raise InputError(f"config generator: {exc}") from None
        self.disc_config = None
        discriminator = None
        if self.adversarial:
            try:
                discriminator = build_discriminator(self.config["discriminator"])
            except ValueError as exc:
                raise InputError(f"config discriminator: {exc}") from None
            self.disc_config = dict(discriminator.config)
        if init_from is None and state is None:
            # Taps the crop cannot reach only ever read padding (no gradient): left at their random
            # initial values they would add noise on capture tiles larger than the crop.
            zeroed, changed = zero_unreached_aspp_taps(generator.state_dict(), self.gen_config,
                                                       int(self.config["crop_size"]))
            if changed:
                generator.load_state_dict(zeroed)
        if init_from is not None and state is None:
            init = load_checkpoint(init_from)
            try:
                generator.load_state_dict(inference_weights(init))
            except RuntimeError as exc:
                raise ModelError(f"{init_from}: generator weights do not fit config generator ({exc})") from None
        generator.to(self.device)
        if discriminator is not None:
            discriminator.to(self.device)

        opt = self.config["optimizer"]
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
        lr_factor(0, self.config["schedule"], int(self.config["steps"]))  # validates the schedule type

        self.step = 0
        self.best: float | None = None
        self.metrics: dict[str, Any] = {}
        self.wall_seconds = 0.0
        if state is not None:
            try:
                generator.load_state_dict(state["generator"])
                if discriminator is not None:
                    if state.get("discriminator") is None:
                        raise ModelError(f"{resume}: checkpoint has no discriminator to resume")
                    discriminator.load_state_dict(state["discriminator"])
                # A slim checkpoint (checkpoint.slim_checkpoint) has no optimizer state: Adam
                # then starts fresh moment estimates, everything else resumes exactly.
                if state.get("optimizers") is not None:
                    self.opt_g.load_state_dict(state["optimizers"]["generator"])
                    if self.opt_d is not None:
                        self.opt_d.load_state_dict(state["optimizers"]["discriminator"])
            except (KeyError, RuntimeError, ValueError) as exc:
                raise ModelError(f"{resume}: checkpoint does not match this run ({exc})") from None
            self.step = int(state["step"])
            self.best = state.get("best")
            self.metrics = dict(state.get("metrics") or {})
            self.wall_seconds = float(state.get("wall_seconds", 0.0))
            set_rng_state(state["rng"])

        # The average starts from the run's starting weights, also when the resumed checkpoint has
        # none, so turning it on mid-run averages from there.
        self.ema_decay = float(self.config.get("ema_decay", 0.0))
        self.ema: nn.Module | None = None
        self.ema_updates = 0
        if self.ema_decay > 0:
            self.ema = copy.deepcopy(generator).eval().requires_grad_(False)
            if state is not None and state.get("generator_ema") is not None:
                try:
                    self.ema.load_state_dict(state["generator_ema"])
                except RuntimeError as exc:
                    raise ModelError(f"{resume}: checkpoint's generator_ema does not fit ({exc})") from None
                self.ema_updates = int(state.get("ema_updates", 0))

        self.generator = generator
        self.discriminator = discriminator
        if self.dist.enabled:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.generator = nn.parallel.DistributedDataParallel(generator, device_ids=ids)
            if discriminator is not None:
                self.discriminator = nn.parallel.DistributedDataParallel(discriminator, device_ids=ids)

        self.data = DataStream(self.config, rank=self.dist.rank, device=self.device)
        self.real_batch = int(self.config["real_batch_size"]) or int(self.config["batch_size"])
        self.validation = None
        if self.dist.is_main and int(self.config["validation"]["every"]) > 0 and self.config["validation"]["datasets"]:
            val = self.config["validation"]
            self.validation = build_validation_set(
                _load_split(self.config), Path(self.config["data"]["root"]).expanduser(),
                datasets=list(val["datasets"]), size=int(val["size"]), device=self.device,
                lightings=list(val["lightings"]), seed=int(val["seed"]),
                max_items=int(val.get("max_items") or 0) or None)
        self._stop = False

    # -------------------------------------------------------------------- one step

    def request_stop(self) -> None:
        """Ask the loop to stop after the current step (signal handlers call this)."""
        self._stop = True

    def forward(self, batch: Batch, *, adversarial: bool | None = None) -> dict[str, torch.Tensor | None]:
        """Generator outputs for one batch: ``pred`` (synthetic inputs), ``pred_real`` (real photos,
        or None), and the generator inputs ``x_syn`` / ``x_real`` in [-1, 1].

        The real photos go through the generator only when the adversarial term is active
        (``adversarial`` defaults to: enabled and past ``loss.adversarial_start``). One pass over
        both streams, so that DDP reduces the gradients once per step.
        """
        if adversarial is None:
            adversarial = self.adversarial and self.step >= int(self.config["loss"]["adversarial_start"])
        b = batch.svbrdf.shape[0]
        x_syn = batch.image * 2.0 - 1.0
        x_real = batch.real * 2.0 - 1.0 if (adversarial and batch.real is not None) else None
        inputs = x_syn if x_real is None else torch.cat([x_syn, x_real])
        with _precision_ctx(self.device, self.precision):
            out = self.generator(inputs).float()
        return {"pred": out[:b], "pred_real": out[b:] if x_real is not None else None, "x_syn": x_syn,
                "x_real": x_real}

    def discriminator_loss(self, batch: Batch, fwd: Mapping[str, torch.Tensor | None]) -> torch.Tensor:
        """``L_D``: GT maps are real, outputs for synthetic inputs and for real photos are fake."""
        from .losses import adversarial_loss

        objective = adversarial_loss(self.config["loss"]["gan"])
        pred, pred_real, x_syn, x_real = fwd["pred"], fwd["pred_real"], fwd["x_syn"], fwd["x_real"]
        fake_maps = pred.detach() if pred_real is None else torch.cat([pred.detach(), pred_real.detach()])
        fake_photo = x_syn if x_real is None else torch.cat([x_syn, x_real])
        with _precision_ctx(self.device, self.precision):
            real_logits = self.discriminator(batch.svbrdf, x_syn)
            fake_logits = self.discriminator(fake_maps, fake_photo)
        return objective.discriminator(real_logits, fake_logits)

    def generator_terms(self, batch: Batch, fwd: Mapping[str, torch.Tensor | None]
                        ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``L_sup`` on the synthetic outputs and the adversarial term of each stream.

        Returns ``(l_sup, terms)``: ``terms`` has ``parts`` of L_sup (detached, per map) under
        ``sup_<map>``, and ``adv_syn`` / ``adv_real`` (with gradient) when they apply. Real-photo
        outputs get only the adversarial term. The discriminator's parameters get no gradient.
        """
        from .losses import adversarial_loss

        cfg = self.config["loss"]
        l_sup, terms = self.supervised_terms(batch, fwd)
        if self.discriminator is not None:
            objective = adversarial_loss(cfg["gan"])
            d_plain = ddp.unwrap(self.discriminator)  # no gradient sync for D in the G step
            _set_requires_grad(d_plain, False)
            try:
                with _precision_ctx(self.device, self.precision):
                    terms["adv_syn"] = objective.generator(d_plain(fwd["pred"], fwd["x_syn"]))
                    if fwd["pred_real"] is not None:
                        terms["adv_real"] = objective.generator(d_plain(fwd["pred_real"], fwd["x_real"]))
            finally:
                _set_requires_grad(d_plain, True)
        return l_sup, terms

    def _adv_active(self) -> bool:
        return self.adversarial and self.step >= int(self.config["loss"]["adversarial_start"])

    def train_step(self, batch: Batch) -> dict[str, float]:
        """One D update, then one G update, on ``batch``; returns the losses (floats)."""
        cfg = self.config["loss"]
        use_adv = self._adv_active()
        self.generator.train()
        fwd = self.forward(batch, adversarial=use_adv)
        losses: dict[str, float] = {}
        if use_adv:
            self.discriminator.train()
            self.opt_d.zero_grad(set_to_none=True)
            d_loss = self.discriminator_loss(batch, fwd)
            self._check_finite("L_D", d_loss)
            d_loss.backward()
            self._clip(self.discriminator)
            self.opt_d.step()
            losses["d"] = float(d_loss.detach())
        self.opt_g.zero_grad(set_to_none=True)
        l_sup, terms = self.generator_terms(batch, fwd) if use_adv else self.supervised_terms(batch, fwd)
        streams = [terms[k] for k in ("adv_syn", "adv_real") if k in terms]
        # L = L_sup + α · mean over streams (a stream's term is ℓ(D(G(x)), real)).
        adv = torch.stack(streams).mean() if streams else l_sup.new_zeros(())
        total = l_sup + float(cfg["alpha"]) * adv
        self._check_finite("L", total)
        total.backward()
        self._clip(self.generator)
        self.opt_g.step()
        self._update_ema()
        losses["sup"] = float(l_sup.detach())
        losses.update({k: float(v.detach()) for k, v in terms.items()})
        if streams:
            losses["adv"] = float(adv.detach())
        losses["total"] = float(total.detach())
        return losses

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
        for e, b in zip(self.ema.buffers(), g.buffers(), strict=True):
            e.copy_(b)
        self.ema_updates += 1

    def inference_generator(self) -> nn.Module:
        """The generator that validation and exports use: the weight average when ``ema_decay`` > 0."""
        return self.ema if self.ema is not None else ddp.unwrap(self.generator)

    def _check_finite(self, name: str, value: torch.Tensor) -> None:
        # Before any update, so that no checkpoint ever holds the diverged weights.
        if not bool(torch.isfinite(value.detach())):
            raise ModelError(f"training diverged at step {self.step + 1}: {name} is {float(value.detach())}; "
                             f"{self.run_dir / 'last.pt'} holds the last checkpoint (try a lower optimizer.lr)")

    def supervised_terms(self, batch: Batch, fwd: Mapping[str, torch.Tensor | None]) -> tuple[torch.Tensor, dict]:
        """L_sup (plus the weighted rendering loss when configured) and its logged parts."""
        from .losses import rendering_loss, supervised_loss

        cfg = self.config["loss"]
        l_sup, parts = supervised_loss(fwd["pred"], batch.svbrdf, beta=float(cfg["beta"]),
                                       weights=cfg.get("map_weights"))
        terms = {f"sup_{k}": v for k, v in parts.items() if "/" not in k}
        weight = float(cfg.get("rendering_weight", 0.0))
        if weight > 0:
            from .scenes import relighting_scenes

            # Its own stream per step and rank: resuming redraws the same scenes and window.
            g = step_generator(self.seed, self.step, self.dist.rank, "rendering-loss")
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
        return l_sup, terms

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

    # -------------------------------------------------------------------- checkpoints

    def state_dict(self) -> dict[str, Any]:
        """The checkpoint dict (see :mod:`surfacenet_cli.training.checkpoint`)."""
        g = ddp.unwrap(self.generator)
        d = ddp.unwrap(self.discriminator) if self.discriminator is not None else None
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
            "step": self.step,
            "rng": rng_state({"seed": self.seed, "rank_seeds": "derive_seed(seed, step, rank, stream)"}),
            "config": self.config,
            "metrics": self.metrics,
            "best": self.best,
            "data": self.data.summary(),
            "wall_seconds": self.wall_seconds,
        }

    def save(self, name: str = "last.pt") -> Path | None:
        """Write ``run_dir/name`` atomically (rank 0 only; other ranks return ``None``)."""
        if not self.dist.is_main:
            return None
        return save_checkpoint(self.state_dict(), self.run_dir / name)

    # -------------------------------------------------------------------- the loop

    def run(self, *, stop_at: int | None = None,
            on_step: Callable[[StepReport], None] | None = None) -> TrainResult:
        """Train until ``config.steps`` (or ``stop_at``) steps are done, or a stop is requested.

        Writes ``last.pt`` every ``checkpoint.every`` steps and at the end (also when stopped),
        ``metrics.jsonl`` lines every ``log_every`` steps and after each validation.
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
                lr = self.set_lr(self.step)
                losses = self.train_step(batch)
                self.step += 1
                seconds = time.perf_counter() - t0
                self.wall_seconds += seconds
                validation = None
                if main and self.validation is not None and (self.step % val_every == 0 or self.step == total):
                    validation = self.validate()
                checkpoint = None
                if main and ckpt_every > 0 and self.step % ckpt_every == 0 and self.step != end:
                    last_path = self.save("last.pt")
                    checkpoint = str(last_path)
                if main and (self.step % log_every == 0 or validation is not None or self.step == end):
                    record = {"step": self.step, "lr": lr, "seconds": round(seconds, 4),
                              "data_seconds": round(data_seconds, 4), **losses}
                    if validation is not None:
                        record["validation"] = validation
                    _append_jsonl(self.run_dir / "metrics.jsonl", record)
                if on_step is not None and main:
                    on_step(StepReport(self.step, total, losses, lr, seconds, validation, checkpoint))
        finally:
            batches.close()  # shuts loader workers down (also on errors)
        for module in (self.generator, self.discriminator):
            if module is not None:
                ddp.broadcast_buffers(module, self.dist)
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
            metrics = evaluate_generator(g, self.validation, device=self.device, precision=self.precision,
                                         batch_size=int(val["batch_size"]))
            idx = snapshot_indices(len(self.validation.names), int(val["snapshot_items"]))
            if idx:
                images, truth = self.validation.images[idx], self.validation.svbrdf[idx]
                with _precision_ctx(self.device, self.precision):
                    pred = g(images * 2.0 - 1.0).float()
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


# ------------------------------------------------------------------------------ validation data


@dataclass
class ValidationSet:
    """Held-out materials with their input photos, on the device.

    Attributes:
        names: ``lighting/group/name`` of each item.
        lightings: ``flash`` or ``natural``, per item.
        groups: the split key of each item (``des19``, ``pbr``).
        images: ``(N, 3, s, s)`` input photos, sRGB in [0, 1].
        svbrdf: ``(N, 10, s, s)`` ground-truth maps.
    """

    names: list[str]
    lightings: list[str]
    groups: list[str]
    images: torch.Tensor
    svbrdf: torch.Tensor


def _square(t: torch.Tensor, size: int, *, svbrdf: bool) -> torch.Tensor:
    """Centre square of a ``(C, H, W)`` tensor resampled to ``size``² (:func:`datasets.crop_resize`)."""
    from .datasets import crop_resize

    _, h, w = t.shape
    side = min(h, w)
    return crop_resize(t.float(), (h - side) // 2, (w - side) // 2, side, size, svbrdf=svbrdf)


def build_validation_set(split: Mapping[str, Any] | None, root: Path, *, datasets: Sequence[str], size: int,
                         device: torch.device, lightings: Sequence[str] = ("flash",), seed: int = 0,
                         max_items: int | None = None) -> ValidationSet:
    """The ``split["validation"]`` materials of the sets in ``datasets``, as ``surfacenet eval`` sees them.

    Items come from :func:`evaluation.build_eval_set` (des19: the dataset authors' flash renders
    under ``flash``; pbr and natural light: our renderer with the training camera effects, seeded
    per material name), so validation during training and ``make eval`` measure the same thing.
    Photos and maps are centre-cropped square and resampled to ``size``; ``max_items`` keeps the
    first items of each lighting.
    """
    from .evaluation import build_eval_set
    from .materials import stack_maps

    if split is None:
        raise InputError("validation needs data.split_file (or set validation.every=0)")
    available = split.get("validation", {})
    missing = [k for k in datasets if k not in available]
    if missing:
        raise InputError(f"validation dataset(s) {', '.join(missing)} not in the split's validation sets "
                         f"({', '.join(available) or 'none'})")
    subset = {"validation": {k: available[k] for k in datasets}}
    names, lights, groups, images, maps = [], [], [], [], []
    for lighting in lightings:
        samples = build_eval_set(root, split=subset, subset="validation", lighting=lighting, seed=seed, size=size)
        for sample in samples[: max_items or None]:
            photo = torch.from_numpy(np.ascontiguousarray(sample.photo.transpose(2, 0, 1)))
            stacked = torch.from_numpy(np.ascontiguousarray(stack_maps(sample.maps).transpose(2, 0, 1)))
            names.append(f"{lighting}/{sample.group}/{sample.name}")
            lights.append(lighting)
            groups.append(sample.group)
            images.append(_square(photo, size, svbrdf=False).clamp(0, 1))
            maps.append(_square(stacked, size, svbrdf=True))
    return ValidationSet(names, lights, groups, torch.stack(images).to(device), torch.stack(maps).to(device))


@torch.no_grad()
def evaluate_generator(generator: nn.Module, vset: ValidationSet, *, device: torch.device, precision: str,
                       batch_size: int = 4) -> dict[str, Any]:
    """Mean paper metrics (:func:`metrics.svbrdf_metrics`) per lighting, per group and over all items.

    Returns ``{lighting: {"all": {metric: mean}, "<group>": {...}}, ..., "score": s}`` where ``s`` is
    the mean over lightings of the all-items rendering RMSE (lower is better; ``best.pt`` follows it).
    """
    from .metrics import svbrdf_metrics

    preds = []
    for i in range(0, len(vset.names), batch_size):
        x = vset.images[i : i + batch_size] * 2.0 - 1.0
        with _precision_ctx(device, precision):
            preds.append(generator(x).float())
    pred = torch.cat(preds)
    per_item = svbrdf_metrics(pred, vset.svbrdf)
    out: dict[str, Any] = {}
    for lighting in dict.fromkeys(vset.lightings):
        table = {}
        for group in ["all", *dict.fromkeys(g for g, li in zip(vset.groups, vset.lightings, strict=True)
                                             if li == lighting)]:
            mask = torch.tensor([li == lighting and (group == "all" or g == group)
                                 for g, li in zip(vset.groups, vset.lightings, strict=True)], device=pred.device)
            table[group] = {k: round(float(v[mask].float().nanmean()), 6) for k, v in per_item.items()}
        out[lighting] = table
    out["score"] = round(float(np.mean([out[li]["all"]["rendering"] for li in dict.fromkeys(vset.lightings)])), 6)
    return out


def snapshot_indices(count: int, items: int) -> list[int]:
    """``items`` indices spread evenly over ``count`` items (first and last included)."""
    if items <= 0 or count == 0:
        return []
    if items >= count:
        return list(range(count))
    return sorted({round(i * (count - 1) / (items - 1)) for i in range(items)}) if items > 1 else [0]


def _display(svbrdf: torch.Tensor) -> list[torch.Tensor]:
    """Maps -> displayable ``(3, H, W)`` tiles in [0, 1]: sRGB albedos, (n+1)/2 normals, grey roughness."""
    from .render import linear_to_srgb

    d = svbrdf[CHANNEL_SLICES["diffuse"]]
    n = svbrdf[CHANNEL_SLICES["normal"]]
    r = svbrdf[CHANNEL_SLICES["roughness"]]
    s = svbrdf[CHANNEL_SLICES["specular"]]
    return [linear_to_srgb(d.clamp(0, 1)), (n + 1) / 2, r.expand(3, -1, -1), linear_to_srgb(s.clamp(0, 1))]


def write_contact_sheet(path: str | Path, images: torch.Tensor, pred: torch.Tensor, target: torch.Tensor) -> Path:
    """One row per item: input photo | predicted diffuse, normal, roughness, specular | true ones.

    ``images`` ``(N, 3, H, W)`` sRGB in [0, 1]; ``pred``/``target`` ``(N, 10, H, W)``. 8-bit PNG,
    written atomically.
    """
    import OpenImageIO as oiio

    rows = []
    for i in range(images.shape[0]):
        tiles = [images[i].float(), *_display(pred[i].float()), *_display(target[i].float())]
        rows.append(torch.cat([t.clamp(0, 1).cpu() for t in tiles], dim=2))
    sheet = np.ascontiguousarray((torch.cat(rows, dim=1).permute(1, 2, 0).numpy() * 255.0 + 0.5).astype(np.uint8))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    out = oiio.ImageOutput.create(str(tmp))
    if out is None:
        raise OSError(f"{path}: cannot create image writer ({oiio.geterror()})")
    try:
        spec = oiio.ImageSpec(sheet.shape[1], sheet.shape[0], 3, "uint8")
        ok = out.open(str(tmp), spec) and out.write_image(sheet)
        error = out.geterror()
        out.close()
        if not ok:
            raise OSError(f"{path}: cannot write contact sheet ({error})")
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    return path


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
