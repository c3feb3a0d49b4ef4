"""Training configuration: the schema (defaults), named presets, file loading and ``--set`` overrides.

A training config is a plain nested dict (JSON-serialisable, stored in every checkpoint). Every key
has a default in :data:`DEFAULTS`; a config file or preset only lists what differs. Unknown keys are
errors that list the valid keys, so a typo never silently falls back to a default.

Schema (``DEFAULTS``)
---------------------
=========================  ==================================================================
key                        meaning
=========================  ==================================================================
``name``                   run name (free text, goes into checkpoints and exports)
``seed``                   master seed; every random draw derives from ``(seed, step, rank)``
``steps``                  total optimisation steps (the schedule's length)
``batch_size``             synthetic samples per step *per process* (paper: 6)
``real_batch_size``        unlabeled real photos per step per process (0 = same as batch_size)
``crop_size``              square training crop in pixels, multiple of 8 (paper: 256); with a
                           ``crop_schedule``, the largest side it may draw
``crop_schedule``          crop-size curriculum, ``[{until, sizes, weights}, ...]`` over the
                           run's fraction (:mod:`.curriculum`); ``[]`` = always ``crop_size``
``channels_last``          keep the networks and their inputs in channels-last memory order
                           (oneDNN's preferred layout on CPU: ~1.4x faster generator steps here)
``device``                 ``cpu``, ``cuda``, ``cuda:N`` or ``auto``
``precision``              ``bf16`` (autocast), ``fp32``, or ``auto``: bf16 where the device
                           computes it in hardware (CUDA, AMX or AVX-512 BF16 CPUs), else fp32
``num_threads``            torch intra-op threads, 0 = torch's default
``deterministic``          ``torch.use_deterministic_algorithms(True)``
``generator``              dict for ``networks.build_generator``
``discriminator``          dict for ``networks.build_discriminator`` (``name`` patch|image,
                           ``with_image``: the discriminator also sees the input photo)
``loss.alpha``             weight of the adversarial term (paper 0.2)
``loss.beta``              weight of 1 - MS-SSIM in L_sup (paper 0.84)
``loss.map_weights``       weight of each map's term in L_sup, ``{map: w}`` (paper: all 1)
``loss.rendering_weight``  weight of an added rendering loss (L1 of log renders; paper: 0 = off)
``loss.rendering_scenes``  random point-light scenes per step for it (``scenes.relighting_scenes``)
``loss.rendering_crop``    side of the random window it renders (0 = the whole crop; renders are
                           the slow part of it)
``loss.gan``               ``standard`` (the paper's log loss) or ``lsgan`` (the authors' code)
``loss.adversarial``       adversarial term on/off (off: L_sup only, no discriminator)
``loss.real_stream``       adversarial term also on outputs for unlabeled real photos
``loss.adversarial_start`` step from which the adversarial term is used (L_sup warm start)
``loss.adversarial_every`` cadence k of the adversarial part: the discriminator update, the
                           real-photo stream and the adversarial term run on every k-th step
                           (from ``adversarial_start``), the term weighted α·k there so that its
                           mean weight per step stays α (1 = every step, the paper)
``optimizer.*``            Adam: ``lr`` (paper 4e-5), ``d_lr`` (null = lr), ``betas``,
                           ``weight_decay``, ``grad_clip`` (0 = off)
``ema_decay``              exponential moving average of the generator weights, updated after
                           every step (0 = off; e.g. 0.999 averages over ~1000 steps, after a
                           warm-up, ``GanStep.ema_decay_now``); when on,
                           validation, ``best.pt`` and exports use the average
``ema_bn_batches``         the average's BatchNorm statistics are re-estimated for its own
                           weights on the generator inputs of the last this many steps before
                           every validation, weight snapshot and final checkpoint (periodic
                           checkpoints keep the last validation's when validation is on; 0 =
                           copy the trained network's, which belong to other weights and to
                           the last ~10 batches only)
``schedule.*``             ``type`` constant|cosine|step, ``warmup_steps`` (linear from 0),
                           ``min_lr_ratio`` (cosine floor), ``milestones``/``gamma`` (step)
``data.root``              folder that relative source paths are resolved against
``data.split_file``        split JSON (``configs/split.json``); null = no split filtering
``data.sources``           list of labeled sources ``{type, path, weight, ...}``; types:
                           ``procedural`` (``pool_size``, ``resolution``, ``refresh_every``,
                           ``families``, ``cache_dir``),
                           ``material_folder`` (pbr-style folders), ``deschaintre`` (map strips);
                           ``split``: the split-file key (``des19``/``pbr``) whose ``train``
                           names are kept (validation names always dropped); a ``deschaintre``
                           source may add ``authors_share`` (share of its samples rendered
                           with the des19 authors' roughness lift ``o + (1 - o) r``, ``o`` =
                           ``roughness_offset``, null = ``fidelity.FidelityConvention``'s) and
                           ``stored_photo_share`` (share of the samples of train strips that
                           have an authors' render in ``input_path``, default the ``input``
                           folder next to ``path``, that use it as the photo); 0 = off
``data.real_photos``       list of ``{path, weight}`` photo folders for the unlabeled stream;
                           the split file's ``real_holdout`` photos are left out
``data.scenes``            keyword arguments of ``datasets.render_inputs``: ``natural_fraction``;
                           ``placement``: a dict of ``scenes.TilePlacement`` fields (``{}`` = its
                           defaults) to render crops as tiles of larger phone photos
``data.light``             with ``generator.light_channels``: the share of flash photos given
                           "light unknown" (``unknown_share``) and the stand-ins for capture's
                           flash-estimate error (``position_std``, ``height_std``; see
                           ``scenes.light_offset_channels``)
``data.augment``           ``flip`` / ``rotate``: random flips and 90° turns of the material;
                           ``scale_range``: window side / crop side, log-uniform (zoom);
                           ``albedo_gain`` / ``albedo_saturation``: log-uniform ranges of the
                           diffuse recolouring (``datasets.recolour_albedo``; [1, 1] = off);
                           ``swap_normals`` / ``flat_normals``: share of samples given another
                           material's normals / flat normals (``datasets.with_normals``; 0 = off);
                           ``roughness_shift``: uniform range of a per-sample shift of the
                           roughness in logit space (``datasets.shift_roughness``; [0, 0] = off)
``data.num_workers``       loader processes preparing maps and photo crops (0: in-process, best
                           on a few CPU cores; rendering always runs on the training device)
``validation.*``           ``every`` (0 = off), ``datasets`` (split keys to validate on),
                           ``lightings`` (``flash``, ``natural``), ``seed`` (of our renders),
                           ``size`` (square size of validation inputs), ``max_items`` (per
                           lighting), ``snapshot_items`` (rows of the contact sheet), ``batch_size``
                           (images, or tiles, per forward), ``tile`` (0: whole images; a side: tiled
                           as capture tiles; ``"trained"``: the largest crop trained at so far, the
                           tile export advises) and ``overlap`` (null: export's default for the tile)
``checkpoint.every``       steps between ``last.pt`` rewrites
``checkpoint.keep_best``   also keep ``best.pt`` (lowest validation rendering RMSE)
``checkpoint.weights_every`` steps between slim weight snapshots ``weights/step_N.pt`` (0 = none):
                           the inference weights (the weight average) for averaging the tail
                           of a run (``scripts/average_checkpoints.py``) or exporting any of them
``checkpoint.weights_keep`` the newest snapshots kept (0 = all)
``log_every``              steps between ``metrics.jsonl`` lines
=========================  ==================================================================
"""

from __future__ import annotations

import copy
import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from ..conventions import MAP_NAMES
from ..errors import InputError
from .curriculum import parse_crop_schedule

__all__ = [
    "DEFAULTS",
    "PRESETS",
    "preset",
    "load_config",
    "merge",
    "apply_overrides",
    "parse_override",
    "validate",
]

#: Dicts passed on to other modules as keyword arguments: any key may be added (they check them).
_FREE_KEYS = {"generator", "discriminator", "data.scenes", "data.scenes.placement"}

DEFAULTS: dict[str, Any] = {
    "name": "surfacenet",
    "seed": 0,
    "steps": 250_000,
    "batch_size": 6,
    "real_batch_size": 0,
    "crop_size": 256,
    "crop_schedule": [],
    "channels_last": False,
    "device": "auto",
    "precision": "auto",
    "num_threads": 0,
    "deterministic": False,
    "generator": {"name": "paper"},
    "discriminator": {"name": "patch", "with_image": False},
    "loss": {
        "alpha": 0.2,
        "beta": 0.84,
        "map_weights": {"diffuse": 1.0, "normal": 1.0, "roughness": 1.0, "specular": 1.0},
        "rendering_weight": 0.0,
        "rendering_scenes": 2,
        "rendering_crop": 96,
        "gan": "standard",
        "adversarial": True,
        "real_stream": True,
        "adversarial_start": 0,
        "adversarial_every": 1,
    },
    "optimizer": {"lr": 4e-5, "d_lr": None, "betas": [0.9, 0.999], "weight_decay": 0.0, "grad_clip": 0.0},
    "ema_decay": 0.0,
    "ema_bn_batches": 32,
    "schedule": {"type": "constant", "warmup_steps": 0, "min_lr_ratio": 0.0, "milestones": [], "gamma": 0.1},
    "data": {
        "root": "../shared/data",
        "split_file": "configs/split.json",
        "sources": [
            {"type": "procedural", "weight": 1.0, "pool_size": 64, "resolution": 384, "refresh_every": 1},
            {"type": "material_folder", "path": "pbr", "weight": 0.5, "split": "pbr"},
            {"type": "deschaintre", "path": "des19/gt", "weight": 0.5, "split": "des19"},
        ],
        "real_photos": [{"path": "real", "weight": 1.0}],
        "scenes": {},
        "light": {"unknown_share": 0.3, "position_std": 0.04, "height_std": 0.2},
        "augment": {"flip": True, "rotate": True, "scale_range": [1.0, 1.0], "albedo_gain": [1.0, 1.0],
                    "albedo_saturation": [1.0, 1.0], "swap_normals": 0.0, "flat_normals": 0.0,
                    "roughness_shift": [0.0, 0.0]},
        "num_workers": 0,
    },
    "validation": {
        "every": 1000,
        "datasets": ["des19", "pbr"],
        "lightings": ["flash", "natural"],
        "seed": 0,
        "size": 256,
        "max_items": 0,
        "snapshot_items": 4,
        "batch_size": 4,
        "tile": 0,
        "overlap": None,
    },
    "checkpoint": {"every": 250, "keep_best": True, "weights_every": 0, "weights_keep": 0},
    "log_every": 10,
}

#: A generator of a few thousand parameters for tests and smoke runs.
_TINY_GENERATOR = {
    "name": "compact", "layers": [1, 1, 1, 1], "widths": [8, 8, 16, 16], "stem": 8,
    "aspp_channels": 16, "aspp_rates": [2, 4, 6], "decoder_channels": [16, 8, 8],
}

#: The compact-cpu crop curriculum (:mod:`.curriculum`): 70 % of the steps at 96 or 128 px (mean
#: ~113 px), 25 % at 128-192, the last 5 % at 192-256; mean crop over the run ~134 px.
_CPU_CROP_SCHEDULE = [
    {"until": 0.7, "sizes": [96, 128], "weights": [1, 1]},
    {"until": 0.95, "sizes": [128, 192], "weights": [1, 1]},
    {"until": 1.0, "sizes": [192, 256], "weights": [1, 1]},
]

#: Named presets: overrides of :data:`DEFAULTS`, or of the preset named by ``_base``
#: (``configs/<name>.json`` hold them fully resolved).
PRESETS: dict[str, dict[str, Any]] = {
    # The paper: ResNet-101 generator, batch 6, 256² crops, Adam 4e-5, alpha 0.2, log GAN.
    "paper": {"name": "paper", "generator": {"name": "paper"}},
    # The authors' released variant: ResNet-50, LSGAN, alpha 0.015, no real-photo stream.
    "authors-code": {
        "name": "authors-code",
        "generator": {"name": "resnet50"},
        "loss": {"gan": "lsgan", "alpha": 0.015, "real_stream": False},
    },
    # The compact default trained on 2 CPU cores (measured by `make bench-train`, docs/training.md):
    # a crop-size curriculum (most steps at 96-128 px, larger sides late), the adversarial part every
    # 4th step, channels-last networks, warm-up then cosine decay over the campaign's 84 k steps
    # (504 k samples); higher lr than the paper's 4e-5, which needs its 250 k steps. Light channels,
    # centred flash photos, the roughness shift and the zoom range are the long run's forks that
    # beat their parents at equal budget (docs/training-log.md, sessions 8-14).
    "compact-cpu": {
        "name": "compact-cpu",
        "steps": 84_000,
        "batch_size": 6,
        "crop_size": 256,
        "crop_schedule": _CPU_CROP_SCHEDULE,
        "channels_last": True,
        "device": "cpu",
        # Two torch threads plus one loader process (which also renders) at a lower priority,
        # with passively waiting OpenMP threads (`surfacenet train` sets OMP_WAIT_POLICY): the
        # loader fills the step's idle moments (1.18x the samples/s of one thread + the loader
        # on its own core; make bench-train). On a machine shared with other jobs use --threads 1.
        "num_threads": 2,
        "real_batch_size": 3,
        # No ASPP image pooling: capture's tiles then agree (the pooled summary differs per tile).
        # Light channels: where the flash is relative to each pixel (exact in training, estimated
        # from the photo at capture), so a tile far from the highlight still knows the light.
        "generator": {"name": "compact", "aspp_image_pooling": False, "light_channels": 3},
        # Half the paper's discriminator width: ~4x fewer D FLOPs, in proportion to the compact G.
        "discriminator": {"name": "patch", "base": 32},
        "optimizer": {"lr": 2e-4},
        # Cheap next to a step; a continued 0.2.1 run only looked right as a mean of checkpoints.
        "ema_decay": 0.999,
        # Its BatchNorm statistics from 128 batches: from 32, the same weights' validation swung by
        # as much as between validations (flash specular 0.060-0.076, docs/training-log.md).
        "ema_bn_batches": 128,
        "schedule": {"type": "cosine", "warmup_steps": 200, "min_lr_ratio": 0.05},
        # The shipped model's recipe (models/surfacenet-compact.md): alpha 0.2 let the discriminator
        # win within a few hundred steps; normals weigh 4 and a rendering loss is added, because
        # per-map L1 alone kept them flat for thousands of steps. The discriminator, the real-photo
        # stream and the adversarial term run every 4th step at 4x alpha (the same mean weight).
        "loss": {"adversarial_start": 500, "adversarial_every": 4, "alpha": 0.015,
                 "map_weights": {"normal": 4.0}, "rendering_weight": 1.0},
        "data": {
            "sources": [
                {"type": "procedural", "weight": 1.0, "pool_size": 48, "resolution": 256, "refresh_every": 2},
                {"type": "material_folder", "path": "pbr", "weight": 0.6, "split": "pbr"},
                # Half of the des19 samples rendered with the authors' roughness lift, and 30 % of
                # those of train strips with an authors' render use it as the photo: validation's
                # des19 flash photos are the authors' renders (`surfacenet fidelity`'s findings).
                {"type": "deschaintre", "path": "des19/gt", "weight": 0.4, "split": "des19",
                 "authors_share": 0.5, "stored_photo_share": 0.3, "input_path": "des19/input"},
            ],
            # Three quarters of the flash photos in the paper's setting, the flash over the crop,
            # a quarter tiles of a phone photo 1-10.7x the crop's side, as capture's tiles of a
            # large photo are (scenes.TilePlacement). At its default 65 % of tiles the model called
            # white dielectrics metal (flash specular 0.096 against 0.048 centred; session 10); a
            # quarter was not worse than all-centred at equal budget on validation or on whole
            # phone photos, over 6,000 steps (sessions 16-17). The light channels tell a tile
            # where the flash is.
            "scenes": {"natural_fraction": 0.3, "placement": {"centre_probability": 0.75}},
            # Roughness shifted per sample in logit space (its fit of training materials' roughness
            # did not carry over; session 11), and crop windows 0.25-2x the crop side, so relief
            # 4-8x wider than the training materials' is seen (session 14).
            "augment": {"roughness_shift": [-1.0, 1.0], "scale_range": [0.25, 2.0]},
            "num_workers": 1,
        },
        # Validation runs the generator the way capture runs the exported model: tiled at the
        # largest crop trained at so far (a run at 96/128-px crops read 256-px tiles worse).
        "validation": {"every": 1000, "tile": "trained"},
        # Weight snapshots (~12 MB each) for averaging the tail of the run before an export.
        "checkpoint": {"every": 200, "weights_every": 2000, "weights_keep": 8},
    },
    # The same recipe on one CUDA GPU (rendering on the device, maps and crops made by 12 loader
    # processes): its checkpoints continue on the CPU with `surfacenet train --resume CKPT --device
    # cpu --threads 1 --set data.num_workers=1` (docs/training.md).
    "compact-gpu": {
        "_base": "compact-cpu",
        "name": "compact-gpu",
        "device": "cuda",
        "num_threads": 0,
        "data": {"num_workers": 12},
        "validation": {"every": 2000},
        "checkpoint": {"every": 1000},
    },
    # Seconds-long runs for tests and smoke checks: procedural data only, tiny generator, 64² crops.
    "tiny-test": {
        "name": "tiny-test",
        "steps": 30,
        "batch_size": 2,
        "crop_size": 64,
        "device": "cpu",
        "precision": "fp32",
        "generator": _TINY_GENERATOR,
        "discriminator": {"name": "patch", "base": 8},
        "optimizer": {"lr": 1e-3},
        "data": {
            "split_file": None,
            "sources": [{"type": "procedural", "weight": 1.0, "pool_size": 4, "resolution": 64, "refresh_every": 4}],
            "real_photos": [],
        },
        "validation": {"every": 0, "datasets": []},
        "checkpoint": {"every": 10},
        "log_every": 1,
    },
}


def merge(base: Mapping[str, Any], update: Mapping[str, Any], _prefix: str = "") -> dict[str, Any]:
    """Deep-merge ``update`` into a copy of ``base``; dicts merge, everything else replaces.

    Raises :class:`InputError` for a key of ``update`` that ``base`` does not have (naming the valid
    keys), except under the free-form dicts (generator, discriminator, data.scenes and its
    placement), which take any.
    """
    out = copy.deepcopy(dict(base))
    for key, value in update.items():
        path = f"{_prefix}{key}"
        if key not in out:
            if _prefix.rstrip(".") in _FREE_KEYS:
                out[key] = copy.deepcopy(value)
                continue
            valid = ", ".join(f"{_prefix}{k}" for k in sorted(out))
            raise InputError(f"unknown config key {path!r}; valid keys here: {valid}")
        if isinstance(out[key], dict) and isinstance(value, Mapping):
            out[key] = merge(out[key], value, f"{path}.")
        else:
            out[key] = copy.deepcopy(value)
    return out


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse one ``--set key.sub=value``; the value is JSON if it parses, else a plain string."""
    if "=" not in text:
        raise InputError(f"--set expects key=value, got {text!r}")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise InputError(f"--set expects key=value, got {text!r}")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key.split("."), value


def apply_overrides(config: Mapping[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """Apply ``key.sub=value`` overrides (see :func:`parse_override`) through :func:`merge`."""
    out = dict(config)
    for text in overrides:
        keys, value = parse_override(text)
        nested: Any = value
        for key in reversed(keys):
            nested = {key: nested}
        out = merge(out, nested)
    return out


_LIGHTINGS = ("flash", "natural")
_CHOICES = {
    "precision": ("auto", "bf16", "fp32"),
    "loss.gan": ("standard", "lsgan"),
    "schedule.type": ("constant", "cosine", "step"),
    "discriminator.name": ("patch", "image"),
}
_SOURCE_TYPES = ("procedural", "material_folder", "deschaintre")


def _get(config: Mapping[str, Any], dotted: str) -> Any:
    value: Any = config
    for key in dotted.split("."):
        value = value[key]
    return value


def validate(config: Mapping[str, Any]) -> dict[str, Any]:
    """Check values (ranges, choices, source types); returns the config, raises :class:`InputError`."""
    for key, choices in _CHOICES.items():
        if _get(config, key) not in choices:
            raise InputError(f"config {key} must be one of {', '.join(choices)}; got {_get(config, key)!r}")
    for key in ("steps", "batch_size", "crop_size"):
        if not isinstance(config[key], int) or config[key] < 1:
            raise InputError(f"config {key} must be a positive integer; got {config[key]!r}")
    if config["crop_size"] % 8:
        raise InputError(f"config crop_size must be a multiple of 8; got {config['crop_size']}")
    parse_crop_schedule(config["crop_schedule"], int(config["crop_size"]))
    every = config["loss"]["adversarial_every"]
    if not isinstance(every, int) or isinstance(every, bool) or every < 1:
        raise InputError(f"config loss.adversarial_every must be a positive integer; got {every!r}")
    if config["optimizer"]["lr"] <= 0:
        raise InputError(f"config optimizer.lr must be > 0; got {config['optimizer']['lr']}")
    decay = config["ema_decay"]
    if not isinstance(decay, (int, float)) or not 0 <= decay < 1:
        raise InputError(f"config ema_decay must be in [0, 1) (0 = off); got {decay!r}")
    bn_batches = config["ema_bn_batches"]
    if not isinstance(bn_batches, int) or isinstance(bn_batches, bool) or bn_batches < 0:
        raise InputError(f"config ema_bn_batches must be a non-negative integer; got {bn_batches!r}")
    sources = config["data"]["sources"]
    if not isinstance(sources, list) or not sources:
        raise InputError("config data.sources must be a non-empty list of {type, path, weight}")
    for i, source in enumerate(sources):
        if not isinstance(source, Mapping) or source.get("type") not in _SOURCE_TYPES:
            raise InputError(
                f"config data.sources[{i}] needs a type among {', '.join(_SOURCE_TYPES)}; got {source!r}"
            )
        if float(source.get("weight", 1.0)) < 0:
            raise InputError(f"config data.sources[{i}] weight must be >= 0")
        if source["type"] != "procedural" and not source.get("path"):
            raise InputError(f"config data.sources[{i}] ({source['type']}) needs a path")
        _check_des19_options(source, i)
    if sum(float(s.get("weight", 1.0)) for s in sources) <= 0:
        raise InputError("config data.sources weights sum to 0")
    weights = config["loss"].get("map_weights") or {}
    if not isinstance(weights, Mapping) or set(weights) - set(MAP_NAMES) or any(
            not isinstance(w, (int, float)) or w < 0 for w in weights.values()):
        raise InputError(f"config loss.map_weights must map some of {', '.join(MAP_NAMES)} to weights >= 0; "
                         f"got {weights!r}")
    loss = config["loss"]
    if float(loss.get("rendering_weight", 0.0)) < 0 or int(loss.get("rendering_scenes", 1)) < 1 or int(
            loss.get("rendering_crop", 0)) < 0:
        raise InputError("config loss.rendering_weight must be >= 0, loss.rendering_scenes >= 1 and "
                         "loss.rendering_crop >= 0")
    augment = config["data"].get("augment") or {}
    for key in ("scale_range", "albedo_gain", "albedo_saturation"):
        value = augment.get(key, [1.0, 1.0])
        if (not isinstance(value, (list, tuple)) or len(value) != 2
                or not all(isinstance(v, (int, float)) and v > 0 for v in value) or value[0] > value[1]):
            raise InputError(f"config data.augment.{key} must be [low, high] with 0 < low <= high; got {value!r}")
    shift = augment.get("roughness_shift", [0.0, 0.0])
    if (not isinstance(shift, (list, tuple)) or len(shift) != 2 or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and abs(v) <= 10 for v in shift)
            or shift[0] > shift[1]):
        raise InputError(f"config data.augment.roughness_shift must be [low, high] with -10 <= low <= high <= 10; "
                         f"got {shift!r}")
    shares = [augment.get(key, 0.0) for key in ("swap_normals", "flat_normals")]
    if not all(isinstance(v, (int, float)) and 0 <= v <= 1 for v in shares) or sum(shares) > 1:
        raise InputError("config data.augment.swap_normals and flat_normals must be shares in [0, 1] "
                         f"with a sum <= 1; got {shares[0]!r} and {shares[1]!r}")
    for key in ("weights_every", "weights_keep"):
        value = config["checkpoint"].get(key, 0)
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise InputError(f"config checkpoint.{key} must be a non-negative integer; got {value!r}")
    from .validation import validation_tiles

    validation_tiles(config, 0)
    bad = [x for x in config["validation"]["lightings"] if x not in _LIGHTINGS]
    if bad:
        raise InputError(f"config validation.lightings must be among {', '.join(_LIGHTINGS)}; got {bad}")
    for i, folder in enumerate(config["data"]["real_photos"]):
        if not isinstance(folder, Mapping) or not folder.get("path"):
            raise InputError(f"config data.real_photos[{i}] must be {{path, weight}}; got {folder!r}")
    return dict(config)


_DES19_OPTIONS = ("authors_share", "stored_photo_share", "roughness_offset", "input_path")


def _check_des19_options(source: Mapping[str, Any], i: int) -> None:
    """The des19 domain options of a source (``stream._load_bank``): deschaintre sources only."""
    given = [key for key in _DES19_OPTIONS if source.get(key) not in (None, 0, 0.0)]
    if given and source["type"] != "deschaintre":
        raise InputError(f"config data.sources[{i}]: {', '.join(given)} only apply to a deschaintre source")
    for key in ("authors_share", "stored_photo_share"):
        value = source.get(key, 0.0)
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not 0 <= value <= 1:
            raise InputError(f"config data.sources[{i}].{key} must be a share in [0, 1]; got {value!r}")
    offset = source.get("roughness_offset")
    if offset is not None and (not isinstance(offset, (int, float)) or isinstance(offset, bool)
                               or not 0 <= offset < 1):
        raise InputError(f"config data.sources[{i}].roughness_offset must be in [0, 1) or null; got {offset!r}")


def preset(name: str) -> dict[str, Any]:
    """The fully resolved preset ``name``; raises :class:`InputError` listing the presets."""
    if name not in PRESETS:
        raise InputError(f"unknown preset {name!r}; valid presets: {', '.join(sorted(PRESETS))}")
    return validate(_resolve_preset(name))


def _resolve_preset(name: str) -> dict[str, Any]:
    """DEFAULTS <- the preset's ``_base`` preset (resolved the same way) <- the preset."""
    spec = dict(PRESETS[name])
    base = spec.pop("_base", None)
    return merge(DEFAULTS if base is None else _resolve_preset(base), spec)


def load_config(
    path: str | Path | None = None,
    *,
    preset_name: str | None = None,
    overrides: Iterable[str] = (),
) -> dict[str, Any]:
    """Resolve a training config: defaults <- preset or JSON file <- ``--set`` overrides.

    A JSON file may name a base preset with a top-level ``"preset"`` key and list only changes.
    """
    if path is not None and preset_name is not None:
        raise InputError("give either a config file or a preset, not both")
    config: dict[str, Any] = merge(DEFAULTS, {})
    if preset_name is not None:
        config = preset(preset_name)
    elif path is not None:
        path = Path(path)
        try:
            doc = json.loads(path.read_text())
        except FileNotFoundError:
            raise InputError(f"{path}: config file not found") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"{path}: cannot read config file ({exc})") from None
        except json.JSONDecodeError as exc:
            raise InputError(f"{path}: not valid JSON ({exc})") from None
        if not isinstance(doc, dict):
            raise InputError(f"{path}: a config file must hold a JSON object")
        base = doc.pop("preset", None)
        if base is not None:
            config = preset(str(base))
        try:
            config = merge(config, doc)
        except InputError as exc:
            raise InputError(f"{path}: {exc}") from None
    return validate(apply_overrides(config, overrides))
