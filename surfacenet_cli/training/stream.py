"""The training data: labeled sources, the procedural pool, real photos, and the per-step batch.

:meth:`DataStream.batch` is a pure function of ``(seed, rank, step)`` (:mod:`.seeding`), so the
stream has no iterator state to checkpoint. Its CPU part (:meth:`DataStream.materials`) can run in
loader workers; the photos are rendered on the training device (:meth:`DataStream.finish`).
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ..conventions import CHANNEL_SLICES
from ..errors import DatasetError, InputError
from .seeding import BIG_INDEX, derive_seed, randint_below, step_generator

__all__ = ["ProceduralPool", "MaterialBank", "Batch", "DataStream", "load_split"]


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
    """Ground-truth materials kept in memory (by :class:`datasets.MaterialDataset`).

    A ``deschaintre`` source may also render some of its samples the des19 authors' way
    (``authors_share``: maps lifted by ``roughness_offset`` for rendering,
    :func:`datasets.lift_roughness`) and use the authors' stored renders of its training strips as
    the photo of others (``stored_photo_share``); see :func:`_load_bank`.

    Attributes:
        photos: per material, ``None`` or ``(maps, photo)``: the authors' render ``(3, h, w)``
            (sRGB as stored, float32) and the maps resampled to it ``(10, h, w)`` (as validation
            pairs them, :func:`evaluation.des19_pairs`).
    """

    def __init__(self, name: str, dataset: Any, *, authors_share: float = 0.0, roughness_offset: float = 0.0,
                 stored_photo_share: float = 0.0,
                 photos: Sequence[tuple[torch.Tensor, torch.Tensor] | None] | None = None):
        self.name = name
        self.dataset = dataset
        self.authors_share, self.roughness_offset = float(authors_share), float(roughness_offset)
        self.stored_photo_share = float(stored_photo_share)
        self.photos = list(photos) if photos is not None else [None] * len(dataset.maps)

    def __len__(self) -> int:
        return len(self.dataset.maps)

    def maps(self, index: int) -> torch.Tensor:
        return self.dataset.maps[index]

    @property
    def names(self) -> list[str]:
        return self.dataset.names

    @property
    def authors_options(self) -> bool:
        """Whether this source draws the authors' roughness lift or stored photos at all."""
        return self.authors_share > 0 or self.stored_photo_share > 0


def _resolve(root: Path, path: str | os.PathLike) -> Path:
    p = Path(path).expanduser()
    return p if p.is_absolute() else root / p


def load_split(config: Mapping[str, Any]) -> dict[str, Any] | None:
    """The JSON object in ``config.data.split_file`` (``train`` / ``validation`` names per set,
    ``real_holdout`` photos), or ``None`` when no split file is set."""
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
    options: dict[str, Any] = {}
    if spec["type"] == "deschaintre":
        from .fidelity import DEFAULT_CONVENTION

        offset = spec.get("roughness_offset")
        options = {"authors_share": float(spec.get("authors_share", 0.0)),
                   "stored_photo_share": float(spec.get("stored_photo_share", 0.0)),
                   "roughness_offset": DEFAULT_CONVENTION.roughness_offset if offset is None else float(offset)}
        if options["stored_photo_share"] > 0:
            inputs = _resolve(root, spec["input_path"]) if spec.get("input_path") else path.parent / "input"
            options["photos"] = _authors_photos(materials, _stored_photo_names(spec, split, exclude), inputs)
    return MaterialBank(f"{spec['type']}:{path}", dataset, **options)


def _stored_photo_names(spec: Mapping[str, Any], split: Mapping[str, Any] | None, exclude: set[str]) -> set[str]:
    """The names whose authors' render may be trained on: the split's train list for the source's
    key, minus every validation name (a validation photo must never be seen in training)."""
    key = spec.get("split")
    train = (split or {}).get("train", {}).get(key) if key else None
    if train is None:
        raise InputError(f"data.sources ({spec['path']}): stored_photo_share needs a split file with train "
                         "names for the source's split key, so that no validation render is trained on")
    return set(train) - exclude - set((split or {}).get("validation", {}).get(key, []))


def _authors_photos(materials: Sequence[Any], allowed: set[str], inputs: Path,
                    ) -> list[tuple[torch.Tensor, torch.Tensor] | None]:
    """Per material, ``(maps resampled to the photo, photo)`` of its authors' render in ``inputs``
    (first tile of ``NAME.png``, as validation reads it), or ``None``."""
    import numpy as np

    # Validation's own reading and resampling (evaluation.des19_pairs), so that a training pair
    # is exactly the pair validation would show for that strip.
    from .evaluation import _find_image, _first_tile, resize_maps
    from .materials import stack_maps

    def chw(array: Any) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(np.moveaxis(array, -1, 0), dtype=np.float32))

    out: list[tuple[torch.Tensor, torch.Tensor] | None] = []
    for material in materials:
        file = _find_image(inputs, material.name) if material.name in allowed else None
        if file is None:
            out.append(None)
            continue
        photo = _first_tile(file)
        maps = resize_maps(material.maps, photo.shape[:2])
        out.append((chw(stack_maps(maps)), chw(photo)))
    if not any(out):
        raise DatasetError(f"{inputs}: no authors' render of a training strip found (stored_photo_share > 0)")
    return out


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
    return RealPhotoDataset(files, crop_size=crop, seed=seed, samples_per_epoch=BIG_INDEX, on_skip=lambda message: None)


@dataclass
class Batch:
    """One step's data on the device.

    Attributes:
        svbrdf: ``(B, 10, c, c)`` ground-truth maps in the conventions.
        image: ``(B, 3, c, c)`` rendered photos, sRGB in [0, 1].
        real: ``(Br, 3, c, c)`` unlabeled real photos, sRGB in [0, 1], or ``None``.
        names: the material name of each synthetic sample.
        light: ``(B, 3, c, c)`` the photos' light-offset channels
            (:func:`.scenes.light_offset_channels`; zeros where the light is unknown: natural light,
            stored photos), or ``None`` when the generator has no light channels.
    """

    svbrdf: torch.Tensor
    image: torch.Tensor
    real: torch.Tensor | None
    names: list[str] = field(default_factory=list)
    light: torch.Tensor | None = None


def _window(image: torch.Tensor, side: int, g: torch.Generator) -> torch.Tensor:
    """A random ``side``² window of a ``(C, H, W)`` image."""
    h, w = image.shape[-2:]
    top, left = randint_below(g, h - side + 1), randint_below(g, w - side + 1)
    return image[..., top:top + side, left:left + side]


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
        split = load_split(config)
        from .curriculum import parse_crop_schedule

        crop = int(config["crop_size"])
        self.crop = crop
        self.total_steps = int(config["steps"])
        self.crop_phases = parse_crop_schedule(config.get("crop_schedule") or [], crop)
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
        self.roughness_shift = tuple(float(v) for v in aug.get("roughness_shift", (0.0, 0.0)))
        self.scenes = dict(data.get("scenes", {}))
        #: the light-offset channels' settings (``data.light``), or None without them.
        self.light = dict(data.get("light") or {}) if int(config["generator"].get("light_channels", 0)) else None
        from ..rendering.scenes import TilePlacement

        TilePlacement.coerce(self.scenes.get("placement"))  # a bad placement fails here, not at step 1

    def summary(self) -> dict[str, Any]:
        """What the stream draws from (goes into checkpoints and exported models)."""
        out = []
        for source, weight in zip(self.sources, self.weights.tolist(), strict=True):
            if isinstance(source, ProceduralPool):
                out.append({"type": "procedural", "weight": weight, "pool_size": source.pool_size})
            else:
                entry = {"type": source.name, "weight": weight, "materials": len(source)}
                if source.authors_options:
                    entry.update(authors_share=source.authors_share, roughness_offset=source.roughness_offset,
                                 stored_photo_share=source.stored_photo_share,
                                 stored_photos=sum(p is not None for p in source.photos))
                out.append(entry)
        return {"sources": out, "real_photos": 0 if self.photos is None else len(self.photos.images)}

    def materials(self, step: int, batch_size: int, real_batch_size: int) -> dict[str, Any]:
        """The CPU part of step ``step``'s batch: augmented maps and real-photo crops (no rendering).

        Returns ``{"step", "svbrdf": (B, 10, c, c), "real": (Br, 3, c, c) or None, "names"}``,
        a pure function of ``(seed, rank, step)`` (safe to compute in loader workers).
        """
        for source in self.sources:
            if isinstance(source, ProceduralPool):
                source.advance(step)
        crop = self.crop_at(step)
        g = step_generator(self.seed, step, self.rank, "data")
        # The des19 options' choices come from their own stream: with them off, nothing is drawn
        # from it and every other draw of the step is what it was before they existed.
        authors = any(isinstance(s, MaterialBank) and s.authors_options for s in self.sources)
        choice = step_generator(self.seed, step, self.rank, "des19") if authors else None
        picks = torch.multinomial(self.weights, batch_size, replacement=True, generator=g).tolist()
        samples, names, photos, offsets = [], [], [], []
        for i in picks:
            maps, name, photo, offset = self._sample(i, g, crop, choice)
            samples.append(maps)
            names.append(name)
            photos.append(photo)
            offsets.append(offset)
        stored = [photo is not None for photo in photos]
        if self.swap_normals > 0 or self.flat_normals > 0:
            samples, names = self._remix_normals(samples, names, step, crop, keep=stored)
        if self.roughness_shift != (0.0, 0.0):
            samples = self._shift_roughness(samples, step, keep=stored)
        real = None
        if self.photos is not None and real_batch_size > 0:
            rg = step_generator(self.seed, step, self.rank, "real")
            real = torch.stack([self.photos[int(torch.randint(BIG_INDEX, (), generator=rg))]["image"]
                                for _ in range(real_batch_size)])
            if crop < real.shape[-1]:
                # Photo crops come at the largest side; a random window of each gives this step's.
                real = torch.stack([_window(photo, crop, rg) for photo in real])
        part = {"step": step, "svbrdf": torch.stack(samples), "real": real, "names": names}
        if authors:
            # "photo": the stored photos where "stored" (zeros elsewhere); "roughness_offset": the
            # lift each item is rendered with (0 = the maps as they are).
            part["stored"] = torch.tensor(stored, dtype=torch.bool)
            part["photo"] = torch.stack([torch.zeros(3, crop, crop) if p is None else p for p in photos])
            part["roughness_offset"] = torch.tensor(offsets, dtype=torch.float32)
        return part

    def crop_at(self, step: int) -> int:
        """The crop side of step ``step`` (:func:`.curriculum.crop_at`; ``crop_size`` without one)."""
        from .curriculum import crop_at

        return crop_at(self.crop_phases, step, self.total_steps, seed=self.seed, default=self.crop)

    def _sample(self, source_index: int, g: torch.Generator, crop: int, choice: torch.Generator | None = None,
                ) -> tuple[torch.Tensor, str, torch.Tensor | None, float]:
        """One augmented crop of a material drawn uniformly from a source.

        Returns ``(maps (10, crop, crop), name, stored photo (3, crop, crop) or None, roughness
        offset to render with)``. With ``choice`` and a source with the des19 options, two uniform
        draws from ``choice`` decide (independently) whether the sample uses the authors' stored
        photo (``stored_photo_share``, if its strip has one: then the crop, flips and turns are
        taken from the photo and the maps resampled to it, the same for both, and the albedo is
        not recoloured) and whether it is rendered with the lifted roughness (``authors_share``).
        """
        from .datasets import augment

        source = self.sources[source_index]
        k = randint_below(g, len(source))
        name, photo, offset = source.names[k], None, 0.0
        pair = None
        if choice is not None and isinstance(source, MaterialBank) and source.authors_options:
            u_stored, u_authors = torch.rand(2, generator=choice).tolist()
            if source.photos[k] is not None and u_stored < source.stored_photo_share:
                pair = source.photos[k]
            elif u_authors < source.authors_share:
                offset = source.roughness_offset
        if pair is None:
            maps, _ = augment(source.maps(k).float(), crop_size=crop, generator=g,
                              scale_range=self.scale_range, flips=self.flips, rotations=self.rotations,
                              albedo_gain=self.albedo_gain, albedo_saturation=self.albedo_saturation)
            return maps, (f"{name}+authors" if offset else name), None, offset
        maps, photo = augment(pair[0], pair[1], crop_size=crop, generator=g, scale_range=self.scale_range,
                              flips=self.flips, rotations=self.rotations)
        if tuple(self.albedo_gain) != (1.0, 1.0) or tuple(self.albedo_saturation) != (1.0, 1.0):
            # The recolouring's two draws, not used (the photo shows the stored albedo), so that
            # the later samples' draws are the same as without a stored photo.
            torch.rand(2, generator=g)
        return maps, f"{name}+stored", photo, 0.0

    def _remix_normals(self, samples: list[torch.Tensor], names: list[str], step: int, crop: int,
                       keep: Sequence[bool]) -> tuple[list[torch.Tensor], list[str]]:
        """Flatten (``flat_normals``) or swap for another material's (``swap_normals``) the normals
        of a random share of the samples (:func:`datasets.with_normals`), except those marked in
        ``keep`` (stored photos, which show their own relief; their draws are made all the same).
        Draws come from their own stream, so turning this on leaves every other draw of the step
        unchanged."""
        from .datasets import with_normals

        g = step_generator(self.seed, step, self.rank, "normals")
        out_samples, out_names = [], []
        for maps, name, frozen in zip(samples, names, keep, strict=True):
            u = float(torch.rand((), generator=g))
            if u < self.flat_normals and not frozen:
                maps, name = with_normals(maps, None), f"{name}+flat"
            elif u < self.flat_normals + self.swap_normals:
                i = int(torch.multinomial(self.weights, 1, generator=g))
                donor, donor_name, _, _ = self._sample(i, g, crop)
                if not frozen:
                    maps = with_normals(maps, donor[CHANNEL_SLICES["normal"]])
                    name = f"{name}+normals:{donor_name}"
            out_samples.append(maps)
            out_names.append(name)
        return out_samples, out_names

    def _shift_roughness(self, samples: list[torch.Tensor], step: int, keep: Sequence[bool]) -> list[torch.Tensor]:
        """Shift each sample's roughness by a uniform draw from ``roughness_shift`` in logit space
        (:func:`datasets.shift_roughness`), except those marked in ``keep`` (stored photos show
        their own roughness; their draws are made all the same). The draws have their own stream,
        so turning this on leaves every other draw of the step unchanged."""
        from .datasets import shift_roughness

        lo, hi = self.roughness_shift
        g = step_generator(self.seed, step, self.rank, "roughness")
        shifts = (lo + (hi - lo) * torch.rand(len(samples), generator=g, dtype=torch.float64)).tolist()
        return [maps if frozen else shift_roughness(maps, t)
                for maps, t, frozen in zip(samples, shifts, keep, strict=True)]

    def render(self, part: dict[str, Any]) -> dict[str, Any]:
        """Add the photos (``image``) to a :meth:`materials` part, on its tensors' device.

        Items with a stored photo (``part["stored"]``) take it and are not rendered; the others
        are rendered from their maps, with the roughness lifted by ``part["roughness_offset"]``
        (the des19 authors' way, :func:`datasets.lift_roughness`); the maps the network learns,
        ``svbrdf``, stay the stored ones.
        """
        from .datasets import lift_roughness

        g = step_generator(self.seed, part["step"], self.rank, "scene")
        # The light channels' noise has its own stream: the photos are those drawn without them.
        light = None if self.light is None else dict(
            self.light, generator=step_generator(self.seed, part["step"], self.rank, "light"))
        svbrdf = part["svbrdf"]
        if part.get("roughness_offset") is None:
            image, lights = _render_inputs(svbrdf, g, self.scenes, light)
            return {**part, "image": image, "light": lights}
        offset = part["roughness_offset"].to(svbrdf.device)
        if bool((offset > 0).any()):
            svbrdf = lift_roughness(svbrdf, offset)
        stored = part["stored"].to(svbrdf.device)
        image = part["photo"].to(svbrdf.device, dtype=torch.float32).clone()
        # Stored photos' light is not known: zeros, as for natural light.
        lights = None if light is None else torch.zeros_like(image)
        todo = (~stored).nonzero().flatten()
        if todo.numel():
            image[todo], rendered = _render_inputs(svbrdf[todo], g, self.scenes, light)
            if lights is not None:
                lights[todo] = rendered
        return {**part, "image": image, "light": lights}

    def finish(self, part: Mapping[str, Any]) -> Batch:
        """Move :meth:`materials`' output to the device and render its photos there (unless a
        loader worker already rendered them on the CPU)."""
        svbrdf = part["svbrdf"].to(self.device, non_blocking=True)
        if part.get("image") is not None:
            image, light = part["image"].to(self.device, non_blocking=True), part.get("light")
            light = None if light is None else light.to(self.device, non_blocking=True)
        else:
            rendered = self.render({**part, "svbrdf": svbrdf})
            image, light = rendered["image"], rendered["light"]
        real = None if part["real"] is None else part["real"].to(self.device, non_blocking=True)
        return Batch(svbrdf=svbrdf, image=image, real=real, names=list(part["names"]), light=light)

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
        # On the CPU the loader runs below the step's priority: with as many torch threads as
        # cores, it fills the cores' idle moments instead of preempting the step's threads.
        nice = LOADER_NICE if self.device.type == "cpu" else 0
        loader = DataLoader(steps, batch_size=None, shuffle=False, num_workers=workers,
                            pin_memory=self.device.type == "cuda", prefetch_factor=2,
                            worker_init_fn=functools.partial(_init_worker, nice=nice))
        for part in loader:
            yield self.finish(part)


#: Niceness of CPU-training loader processes (see :meth:`DataStream.loader`).
LOADER_NICE = 10


def _init_worker(worker_id: int, *, nice: int = 0) -> None:
    # Ctrl-C reaches the whole process group: the main process stops the run cleanly and ends
    # its workers; a worker dying of the signal first would break the batch it is making.
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if nice:
        os.nice(nice)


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


def _render_inputs(svbrdf: torch.Tensor, g: torch.Generator, scenes: Mapping[str, Any],
                   light: Mapping[str, Any] | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Rendered training photos for a batch of maps, on their device (sRGB in [0, 1]), and their
    light-offset channels (``None`` without ``light``).

    Flash-lit and naturally lit items are rendered in two calls of :func:`datasets.render_inputs`:
    a mixed batch pads every item's light list to the natural scenes' many lights, which costs
    about ten times a flash render for the flash items too.

    ``light`` (``data.light`` plus its ``generator``): flash items get the channels of their
    scene (:func:`.scenes.light_offset_channels` with ``position_std`` and ``height_std``), except
    an ``unknown_share`` of them, which get zeros like the naturally lit items: capture finds no
    flash in some flash photos, and a generator must then still work from the photo alone.
    """
    from ..rendering.scenes import light_offset_channels
    from .datasets import render_inputs

    options = dict(scenes)
    fraction = float(options.pop("natural_fraction", 0.0))
    natural = torch.rand(svbrdf.shape[0], generator=g) < fraction
    out = torch.empty(svbrdf.shape[0], 3, *svbrdf.shape[2:], device=svbrdf.device)
    lights = None if light is None else torch.zeros_like(out)
    with torch.no_grad(), torch.autocast(svbrdf.device.type, enabled=False):
        for mask, share in ((~natural, 0.0), (natural, 1.0)):
            if bool(mask.any()):
                idx = mask.nonzero().flatten().to(svbrdf.device)
                photo, drawn = render_inputs(svbrdf[idx], generator=g, natural_fraction=share, return_scenes=True,
                                             **options)
                out[idx] = photo.float().clamp(0.0, 1.0)
                if lights is not None and share == 0.0:
                    lg = light["generator"]
                    known = torch.rand(idx.numel(), generator=lg) >= float(light.get("unknown_share", 0.0))
                    lights[idx] = light_offset_channels(
                        drawn.tile, *svbrdf.shape[2:], known=known, generator=lg,
                        position_std=float(light.get("position_std", 0.0)),
                        height_std=float(light.get("height_std", 0.0))).to(svbrdf.device)
    return out, lights
