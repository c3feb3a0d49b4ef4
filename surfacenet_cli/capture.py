"""The capture core: which inputs, which outputs, and one photo -> SVBRDF maps.

The ``surfacenet capture`` command is a thin loop over these functions; they raise
:class:`~surfacenet_cli.errors.SurfaceNetError` subclasses and report progress through
callbacks, never printing.

Inputs (:func:`collect_inputs`)
    Files are taken as given (any extension: the reader decides). Folders contribute the files
    with a readable image extension, sorted; ``recursive=True`` descends into subfolders. Hidden
    files are ignored, and so are files that look like this tool's own outputs beside their
    photo (``X_normal.png`` next to ``X.jpg``), so capturing a folder twice does not capture the
    maps of the first run. ``-`` reads paths from stdin, one per line. A missing path, or a
    folder without images, becomes a failed entry; duplicates (same file) are dropped.

Sharding (:func:`shard_entries`)
    ``--shard I/N`` (``0 <= I < N``, zero-based like ``SLURM_ARRAY_TASK_ID``) keeps the entries
    whose rank in the batch sorted by path is ``I`` modulo ``N``. The shards of one batch are
    disjoint, their union is the whole batch, their sizes differ by at most one, and the split does
    not depend on the order in which paths were given.

Outputs (:func:`output_paths`, :func:`planned_outputs`)
    ``{stem}_{map}.{ext}`` in the output folder, or beside the photo without one. Existing files
    are replaced (atomically) unless ``skip_existing`` is set, in which case a photo whose
    outputs *all* exist already is skipped; if only some exist, all are recomputed. Two
    photos of one batch that would write the same file (``a.jpg`` and ``a.png`` in one folder,
    or ``x/a.jpg`` and ``y/a.jpg`` into one output folder), or a photo whose output would
    overwrite another photo of the batch, are reported as failed instead of overwriting each
    other (:func:`find_conflicts`; the first one in sorted order wins).

Maps and workflows (:func:`select_maps`)
    The model estimates diffuse, normal, roughness and specular; basecolor, metallic and orm are
    converted from diffuse and specular (:mod:`surfacenet_cli.pbr`) and height is integrated
    from the normals (:mod:`surfacenet_cli.height`), see :func:`derive_maps`. A workflow names a
    set of maps (``conventions.WORKFLOWS``); the maps written are the union of ``--workflow``'s
    and ``--maps``'s, ``--maps`` alone means exactly those, and neither means the default
    workflow (``spec-rough``, the four model maps).

Material files (``materials``, :mod:`surfacenet_cli.material_files`)
    ``{stem}.gltf`` (glTF 2.0) and ``{stem}.mtlx`` (MaterialX) beside the maps, referencing
    them by relative path. A material file implies the maps it references (:func:`all_maps`):
    glTF basecolor, orm, normal; MaterialX basecolor, metallic, roughness, normal. Material
    files always reference PNG maps, as glTF 2.0 core only has PNG and JPEG textures: with
    ``png`` or ``png16`` those are the maps themselves; with ``tiff``, ``exr`` or ``exr32`` an
    8-bit PNG of each referenced map is written as well (``{stem}_{map}.png``, record key
    ``{map}_png``). Both formats read OpenGL (+Y up) normal maps, so material files with
    ``normal_convention="directx"`` are refused (:func:`check_options`).

No partial outputs
    All maps of a photo are computed before anything is written, written to hidden temporary
    files in the target folder, and only renamed onto their final names when every map has
    been written. If one map fails, the temporary files are removed and no existing file is
    touched. A run killed outright (SIGKILL) cannot remove them; their names carry host and pid
    (:func:`surfacenet_cli.io.temp_path`), and the next run writing into that folder removes
    those whose writer is gone (:func:`remove_interrupted_writes`), never those of a live run.

Numpy-only: part of the capture path.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from . import __version__
from .conventions import (
    DEFAULT_NORMAL_CONVENTION,
    DEFAULT_WORKFLOW,
    DERIVED_FROM,
    HEIGHT_OFFSET_KEY,
    HEIGHT_SCALE_KEY,
    MAP_NAMES,
    MAPS,
    ORM_CHANNELS,
    OUTPUT_MAP_NAMES,
    OUTPUT_MAPS,
    WORKFLOWS,
    output_filename,
)
from .errors import ImageWriteError, InputError, ModelError
from .height import height_from_normals, normalise_height
from .io import get_format, is_readable_image, read_image, remove_stale_partials, temp_path, write_map
from .light import LIGHT_MODES, FlashEstimate, estimate_flash, light_field
from .material_files import material_filename, material_maps, parse_materials, write_material
from .multiscale import area_resize, blend_normals, check_scales, pyramid_shapes
from .pbr import ORM_OCCLUSION, diffuse_specular_to_metal_rough, pack_orm
from .session import Generator, finish_maps, output_affine
from .symmetry import FLIP_COUNTS, flip_averaged
from .tiling import TileGrid, plan_tiles, tiled_inference

__all__ = [
    "InputEntry",
    "CaptureOptions",
    "CaptureRecord",
    "parse_maps",
    "select_maps",
    "model_maps_for",
    "derive_maps",
    "parse_shard",
    "collect_inputs",
    "shard_entries",
    "output_paths",
    "PlannedOutput",
    "all_maps",
    "planned_outputs",
    "check_options",
    "find_conflicts",
    "output_folders",
    "remove_interrupted_writes",
    "tile_settings",
    "write_outputs",
    "pass_grids",
    "estimate_maps",
    "capture_image",
]


@dataclass(frozen=True)
class InputEntry:
    """One entry of a batch.

    Attributes:
        source: the path as given or as found in a folder (what messages and records show).
        path: the file to capture; ``None`` when the entry failed to expand.
        error: why the entry failed (already names ``source``), else ``None``.
    """

    source: str
    path: Path | None
    error: str | None = None


@dataclass(frozen=True)
class CaptureOptions:
    """Settings of one capture run (the command's options).

    Attributes:
        maps: maps to write, any subset of ``conventions.OUTPUT_MAP_NAMES`` (see
            :func:`select_maps`).
        fmt: an :data:`surfacenet_cli.io.FORMATS` key.
        output_dir: folder for all outputs; ``None``: beside each photo.
        tile, overlap: tiling; ``None``: the model's advice (see :func:`tile_settings`).
        batch: tiles per onnxruntime call.
        flips: average each tile over this many flipped/transposed copies (1, 2, 4, 8).
        seamless: treat photos as tileable (wrap padding).
        normal_convention: ``opengl`` or ``directx`` (normal map files only).
        max_pixels: largest photo (width * height); ``None``: the reader's default.
        skip_existing: skip a photo whose outputs all exist.
        materials: material files to write beside the maps (``material_files.MATERIAL_NAMES``:
            ``gltf``, ``mtlx``); they add the maps they reference (see the module docstring).
        scales: multi-scale normals (:mod:`surfacenet_cli.multiscale`): the model also runs on the
            photo downsampled by each scale after the first; ``(1,)``: one full-resolution pass.
        light: for models with light channels: ``auto`` finds the photo's flash
            (:func:`surfacenet_cli.light.estimate_flash`), ``none`` tells the model the light is
            unknown (for photos under other light, or when the estimate is wrong).
        refine: refine the network's maps against the photo (:mod:`surfacenet_cli.refine`; needs
            torch, the ``[fit]`` extra, and a flash photo). A photo that shows the printed marker
            sheet is fitted as a one-photo ``capture-set`` instead (its maps are the window's).
        level: level neighbouring tiles against each other before the blend (removes a grid of
            per-tile levels; :mod:`surfacenet_cli.tiling`); ``None``: the model's advice.
    """

    maps: tuple[str, ...] = MAP_NAMES
    fmt: str = "png"
    output_dir: Path | None = None
    tile: int | None = None
    overlap: int | None = None
    batch: int = 1
    flips: int = 1
    seamless: bool = False
    normal_convention: str = DEFAULT_NORMAL_CONVENTION
    max_pixels: int | None = None
    skip_existing: bool = False
    materials: tuple[str, ...] = ()
    scales: tuple[int, ...] = (1,)
    light: str = "auto"
    refine: bool = False
    level: bool | None = None


@dataclass(frozen=True)
class CaptureRecord:
    """The result of one input; :meth:`to_json` is what ``--json`` prints.

    Attributes:
        input: the entry's ``source``.
        status: ``ok``, ``skipped`` (all outputs existed) or ``error``.
        outputs: map name -> output path (the files written, or that existed when skipped;
            empty on error).
        seconds: wall time spent on this input.
        error: the one-line reason when ``status == "error"``.
        width, height: photo size in pixels (0 when not read).
        tiles: tiles run through the model (all passes of a multi-scale capture).
        scales: the passes' downsampling factors (``CaptureOptions.scales``).
        flash: where the model was told the flash is, ``{x, y, height, confidence}`` in pixels
            (:class:`surfacenet_cli.light.FlashEstimate`); ``None`` when no flash was found or
            the model takes no light channels.
        refine: with ``--refine``: ``{flash_from, rmse_start, rmse, iterations, seconds}`` (the
            photo's re-render RMSE with the network's maps and with the refined ones).
    """

    input: str
    status: str
    outputs: Mapping[str, str] = field(default_factory=dict)
    seconds: float = 0.0
    error: str | None = None
    width: int = 0
    height: int = 0
    tiles: int = 0
    scales: tuple[int, ...] = (1,)
    flash: Mapping[str, float] | None = None
    refine: Mapping[str, Any] | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "input": self.input,
            "status": self.status,
            "outputs": dict(self.outputs),
            "seconds": round(self.seconds, 4),
            "error": self.error,
            "width": self.width,
            "height": self.height,
            "tiles": self.tiles,
            "scales": list(self.scales),
            "flash": None if self.flash is None else dict(self.flash),
            "refine": None if self.refine is None else dict(self.refine),
        }


def parse_maps(text: str) -> tuple[str, ...]:
    """``"normal,diffuse"`` -> maps in canonical order (``conventions.OUTPUT_MAP_NAMES``).

    Raises:
        ValueError: no name, or an unknown one; the message lists the valid names.
    """
    names = [n.strip() for n in text.split(",") if n.strip()]
    valid = ", ".join(OUTPUT_MAP_NAMES)
    if not names:
        raise ValueError(f"no map given; valid maps: {valid}")
    unknown = [n for n in names if n not in OUTPUT_MAPS]
    if unknown:
        raise ValueError(f"unknown map {unknown[0]!r}; valid maps: {valid}")
    return tuple(n for n in OUTPUT_MAP_NAMES if n in names)


def select_maps(maps: str | Sequence[str] | None = None, workflow: str | None = None) -> tuple[str, ...]:
    """The maps to write from ``--maps`` and ``--workflow``, in canonical order.

    The rule: both given -> the union (``--workflow metal-rough --maps height`` adds the height
    to the workflow's maps); only ``maps`` -> exactly those; only ``workflow`` -> its maps;
    neither -> the :data:`~surfacenet_cli.conventions.DEFAULT_WORKFLOW`'s.

    Args:
        maps: comma-separated names (as ``--maps`` takes them) or a sequence of names.
        workflow: a ``conventions.WORKFLOWS`` key.

    Raises:
        ValueError: an unknown map or workflow; the message lists the valid names.
    """
    chosen: set[str] = set()
    if workflow is not None:
        if workflow not in WORKFLOWS:
            raise ValueError(f"unknown workflow {workflow!r}; valid workflows: {', '.join(WORKFLOWS)}")
        chosen.update(WORKFLOWS[workflow])
    if maps is not None:
        chosen.update(parse_maps(maps if isinstance(maps, str) else ",".join(maps)))
    if not chosen:
        chosen.update(WORKFLOWS[DEFAULT_WORKFLOW])
    return tuple(n for n in OUTPUT_MAP_NAMES if n in chosen)


def model_maps_for(maps: Iterable[str]) -> tuple[str, ...]:
    """The model maps needed to produce ``maps`` (derived maps pull in their sources), canonical order."""
    needed: set[str] = set()
    for name in maps:
        needed.update(DERIVED_FROM.get(name, (name,)))
    return tuple(n for n in MAP_NAMES if n in needed)


# Rows converted at a time by derive_maps: the conversion's float temporaries stay band-sized.
_DERIVE_BAND_ROWS = 256


def derive_maps(model_maps: Mapping[str, np.ndarray], maps: Sequence[str], *, seamless: bool = False
                ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
    """The requested ``maps`` from the model's maps, with the metadata each derived file carries.

    Args:
        model_maps: ``{name: (H, W, C) float32}`` in the conventions, holding at least
            :func:`model_maps_for` ``(maps)``.
        maps: the maps wanted (any of ``conventions.OUTPUT_MAP_NAMES``).
        seamless: integrate the height periodically (the map tiles) instead of mirror-extended.

    Returns:
        ``({map: (H, W, C) float32}, {map: extra metadata})`` in canonical order. Model maps are
        passed through (the same arrays); basecolor/metallic come from
        :func:`~surfacenet_cli.pbr.diffuse_specular_to_metal_rough`, orm from
        :func:`~surfacenet_cli.pbr.pack_orm` (occlusion 1), height from
        :func:`~surfacenet_cli.height.height_from_normals` normalised to [0, 1], its
        metadata holding ``height_scale`` and ``height_offset`` (``z = value * scale + offset``,
        pixel pitches).

    Raises:
        KeyError: a needed model map is missing from ``model_maps``.
    """
    wanted = [n for n in OUTPUT_MAP_NAMES if n in maps]
    out: dict[str, np.ndarray] = {}
    extra: dict[str, dict[str, Any]] = {}
    base = metal = None
    if {"basecolor", "metallic", "orm"} & set(wanted):
        diffuse, specular = model_maps["diffuse"], model_maps["specular"]
        height, width = diffuse.shape[:2]
        base = np.empty((height, width, 3), np.float32) if "basecolor" in wanted else None
        metal = np.empty((height, width, 1), np.float32)
        for top in range(0, height, _DERIVE_BAND_ROWS):
            band = slice(top, top + _DERIVE_BAND_ROWS)
            b, m = diffuse_specular_to_metal_rough(diffuse[band], specular[band])
            metal[band] = m
            if base is not None:
                base[band] = b
    for name in wanted:
        if name in MAPS:
            out[name] = model_maps[name]
        elif name == "basecolor":
            out[name] = base
        elif name == "metallic":
            out[name] = metal
        elif name == "orm":
            out[name] = pack_orm(model_maps["roughness"], metal)
            extra[name] = {"orm_channels": ",".join(ORM_CHANNELS), "occlusion": f"{ORM_OCCLUSION:g} (not estimated)"}
        elif name == "height":
            value, scale, offset = normalise_height(height_from_normals(model_maps["normal"], seamless=seamless))
            out[name] = value[..., None]
            extra[name] = {HEIGHT_SCALE_KEY: scale, HEIGHT_OFFSET_KEY: offset, "height_unit": "pixel pitch",
                           "height_method": "frankot-chellappa " + ("periodic" if seamless else "mirrored")}
    return out, extra


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` -> ``(I, N)`` with ``0 <= I < N``; raises ``ValueError`` saying what is wrong."""
    index, sep, count = text.partition("/")
    try:
        if not sep:
            raise ValueError
        i, n = int(index), int(count)
    except ValueError:
        raise ValueError(f"shard must look like I/N (for example 0/4), got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise ValueError(f"shard {text!r}: need N >= 1 and 0 <= I < N (shards are numbered from 0)")
    return i, n


def _is_own_output(path: Path, siblings: set[str]) -> bool:
    """Whether ``path`` is ``X_{map}.ext`` with a readable photo ``X.*`` in the same folder."""
    stem = path.stem
    for name in OUTPUT_MAP_NAMES:
        suffix = f"_{name}"
        if stem.endswith(suffix) and stem[: -len(suffix)] in siblings:
            return True
    return False


def _scan_folder(folder: Path, recursive: bool) -> list[Path]:
    found: list[Path] = []
    walker = os.walk(folder) if recursive else [(str(folder), [], None)]
    for root, dirs, files in walker:
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        names = files if files is not None else [e.name for e in os.scandir(root) if e.is_file()]
        images = sorted(n for n in names if not n.startswith(".") and is_readable_image(n))
        stems = {Path(n).stem for n in images}
        found.extend(p for p in (Path(root) / n for n in images) if not _is_own_output(p, stems))
    return sorted(found)


def _expand(arg: str, recursive: bool) -> list[InputEntry]:
    path = Path(arg)
    if path.is_dir():
        try:
            files = _scan_folder(path, recursive)
        except OSError as exc:
            return [InputEntry(arg, None, f"{arg}: cannot list folder: {exc.strerror or exc}")]
        if not files:
            where = "or its subfolders " if recursive else ""
            hint = "" if recursive else " (use --recursive to look into subfolders)"
            return [InputEntry(arg, None, f"{arg}: folder {where}has no images{hint}")]
        return [InputEntry(str(f), f) for f in files]
    if not path.exists():
        return [InputEntry(arg, None, f"{arg}: no such file or folder")]
    return [InputEntry(arg, path)]


def collect_inputs(args: Sequence[str], *, recursive: bool = False, stdin: TextIO | None = None) -> list[InputEntry]:
    """Expand command-line paths into batch entries (see the module docstring).

    Args:
        args: files, folders, and ``-`` (read paths from ``stdin``, one per line; blank lines
            are ignored, other whitespace is part of the name).
        recursive: descend into subfolders of folders.
        stdin: the stream ``-`` reads.

    Returns:
        The entries in the order given (folders expanded in sorted order), duplicates removed.
    """
    raw: list[str] = []
    for arg in args:
        if arg == "-":
            if stdin is None:
                raise InputError("'-' given but there is no stdin to read paths from")
            raw.extend(line.rstrip("\r\n") for line in stdin if line.strip())
        else:
            raw.append(arg)
    entries: list[InputEntry] = []
    seen: set[str] = set()
    for arg in raw:
        for entry in _expand(arg, recursive):
            key = os.path.realpath(entry.path) if entry.path is not None else f"error:{entry.source}"
            if key not in seen:
                seen.add(key)
                entries.append(entry)
    return entries


def _sort_key(entry: InputEntry) -> tuple[str, str]:
    return os.path.normpath(entry.source), entry.source


def shard_entries(entries: Sequence[InputEntry], index: int, count: int) -> list[InputEntry]:
    """The entries of shard ``index`` of ``count`` (see the module docstring), in their order."""
    order = sorted(range(len(entries)), key=lambda k: _sort_key(entries[k]))
    keep = {k for rank, k in enumerate(order) if rank % count == index}
    return [e for k, e in enumerate(entries) if k in keep]


def output_paths(path: Path, maps: Iterable[str], fmt: str, output_dir: Path | None = None) -> dict[str, Path]:
    """``{map: output path}``: ``{stem}_{map}.{ext}`` in ``output_dir`` or beside ``path``."""
    extension = get_format(fmt).extension
    folder = output_dir if output_dir is not None else path.parent
    return {name: folder / output_filename(path.stem, name, extension) for name in maps}


@dataclass(frozen=True)
class PlannedOutput:
    """One file :func:`capture_image` writes for a photo.

    Attributes:
        path: where.
        map_name: the map it holds (``None`` for a material file).
        fmt: the map's :data:`surfacenet_cli.io.FORMATS` key (``None`` for a material file).
        material: the ``material_files.MATERIAL_FORMATS`` key of a material file, else ``None``.
    """

    path: Path
    map_name: str | None = None
    fmt: str | None = None
    material: str | None = None


def all_maps(options: CaptureOptions) -> tuple[str, ...]:
    """``options.maps`` plus the maps ``options.materials`` reference, in canonical order."""
    wanted = set(options.maps) | set(material_maps(options.materials))
    return tuple(n for n in OUTPUT_MAP_NAMES if n in wanted)


def planned_outputs(path: Path, options: CaptureOptions) -> dict[str, PlannedOutput]:
    """Every file a capture of ``path`` writes, by record key (see the module docstring).

    Keys: map names (``{stem}_{map}.{ext}`` in ``options.fmt``), ``{map}_png`` (the 8-bit PNG
    of a map a material file references, when ``options.fmt`` is not a PNG format) and the
    material names (``{stem}.gltf``, ``{stem}.mtlx``).
    """
    out = {name: PlannedOutput(p, name, options.fmt)
           for name, p in output_paths(path, all_maps(options), options.fmt, options.output_dir).items()}
    if not options.materials:
        return out
    if get_format(options.fmt).extension != "png":
        pngs = output_paths(path, material_maps(options.materials), "png", options.output_dir)
        out.update({f"{name}_png": PlannedOutput(p, name, "png") for name, p in pngs.items()})
    folder = _output_folder(path, options)
    for material in options.materials:
        out[material] = PlannedOutput(folder / material_filename(path.stem, material), material=material)
    return out


def _output_folder(path: Path, options: CaptureOptions) -> Path:
    """The folder of a photo's outputs: ``options.output_dir``, else the photo's folder."""
    return options.output_dir if options.output_dir is not None else path.parent


def _material_textures(outputs: Mapping[str, PlannedOutput]) -> dict[str, str]:
    """``{map: file name}`` of the PNG maps the material files reference (all in one folder)."""
    maps = {o.map_name for o in outputs.values() if o.map_name is not None}
    return {m: (outputs.get(f"{m}_png") or outputs[m]).path.name for m in maps}


def check_options(options: CaptureOptions) -> None:
    """Refuse settings that cannot work together, before any photo is read.

    Raises:
        InputError: an unknown material file, invalid scales, or material files with DirectX normal maps.
    """
    try:
        parse_materials(",".join(options.materials))
    except ValueError as exc:
        raise InputError(str(exc)) from None
    try:
        check_scales(options.scales)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    if options.light not in LIGHT_MODES:
        raise InputError(f"light must be one of {', '.join(LIGHT_MODES)}, got {options.light!r}")
    if options.materials and options.normal_convention != "opengl":
        raise InputError("--material needs OpenGL normal maps (+Y up), the convention glTF and MaterialX read; "
                         f"drop --normal-convention {options.normal_convention}")


def find_conflicts(entries: Sequence[InputEntry], options: CaptureOptions) -> dict[str, str]:
    """Entries that would overwrite another entry's outputs or input: ``{source: reason}``.

    Checked over the whole batch before sharding, so every shard reaches the same verdict.
    """
    valid = sorted((e for e in entries if e.path is not None), key=_sort_key)
    inputs = {os.path.realpath(e.path): e.source for e in valid}
    owner: dict[str, str] = {}
    conflicts: dict[str, str] = {}
    for entry in valid:
        for out in (o.path for o in planned_outputs(entry.path, options).values()):
            key = os.path.realpath(out)
            if key in inputs:
                conflicts[entry.source] = f"{entry.source}: its output {out} would overwrite the input {inputs[key]}"
                break
            if key in owner and owner[key] != entry.source:
                conflicts[entry.source] = (
                    f"{entry.source}: its output {out} would also be written by {owner[key]}; rename one of them"
                )
                break
        else:
            for out in planned_outputs(entry.path, options).values():
                owner[os.path.realpath(out.path)] = entry.source
    return conflicts


def output_folders(entries: Sequence[InputEntry], options: CaptureOptions) -> list[Path]:
    """The folders a run over ``entries`` writes into (the output folder, or each photo's folder), sorted."""
    if options.output_dir is not None:
        return [options.output_dir]
    return sorted({entry.path.parent for entry in entries if entry.path is not None})


def remove_interrupted_writes(entries: Sequence[InputEntry], options: CaptureOptions) -> list[str]:
    """Remove what killed runs of this tool left in the run's :func:`output_folders`.

    See :func:`surfacenet_cli.io.remove_stale_partials`: only hidden temporary files of this
    tool's naming whose writer is gone; files of a concurrent live run (another shard) are kept.
    A folder that does not exist or cannot be listed is passed over (writing into it fails later
    with its own message).

    Returns:
        The removed paths.
    """
    removed: list[str] = []
    for folder in output_folders(entries, options):
        try:
            removed += remove_stale_partials(folder)
        except OSError:
            continue
    return removed


def tile_settings(generator: Generator, tile: int | None, overlap: int | None) -> tuple[int, int]:
    """The tile size and overlap to use: the given values, else the model's advice.

    The model's advised overlap is reduced to half the tile when a smaller ``tile`` is given;
    an explicit overlap over half the tile is an error.

    Raises:
        InputError: ``tile < 1``, ``overlap < 0`` or an explicit overlap over half the tile.
    """
    multiple = generator.contract.input.multiple_of
    size = tile if tile is not None else generator.contract.tile_size
    if size < 1:
        raise InputError(f"tile size must be >= 1, got {size}")
    rounded = -(-size // multiple) * multiple
    if overlap is None:
        return size, min(generator.contract.tile_overlap, rounded // 2)
    if overlap < 0 or 2 * overlap > rounded:
        raise InputError(f"overlap must be between 0 and half the tile size ({rounded // 2}), got {overlap}")
    return size, overlap


def _check_writable(folder: Path, source: str) -> None:
    if not folder.is_dir():
        raise ImageWriteError(f"{source}: output folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ImageWriteError(f"{source}: output folder {folder} is not writable")


def write_outputs(maps: Mapping[str, np.ndarray], outputs: Mapping[str, PlannedOutput], options: CaptureOptions,
                  metadata: Mapping[str, Any], map_metadata: Mapping[str, Mapping[str, Any]] | None = None,
                  *, stem: str = "", extra_files: Mapping[Path, str] | None = None) -> None:
    """Write every output to a hidden temporary file, then rename them all; on failure remove the temps.

    ``map_metadata``: extra attributes of single maps (the height's scale), over ``metadata``.
    ``stem``: the material name of material files (the photo's stem).
    ``extra_files``: text files written in the same all-or-nothing batch (``capture-set``'s ``fit.json``).
    """
    targets = {key: out.path for key, out in outputs.items()}
    texts = {f"file:{path}": (Path(path), text) for path, text in (extra_files or {}).items()}
    targets.update({key: path for key, (path, _) in texts.items()})
    textures = _material_textures(outputs)
    for target in targets.values():
        # Checked before anything is written: a rename onto a folder would fail half-way.
        if target.is_dir():
            raise ImageWriteError(f"{target}: a folder of that name exists")
    temps: dict[str, Path] = {}
    try:
        for name, target in targets.items():
            temp = Path(temp_path(target, "partial"))
            temps[name] = temp
            if name in texts:
                temp.write_text(texts[name][1], encoding="utf-8")
                continue
            planned = outputs[name]
            try:
                if planned.material is not None:
                    write_material(planned.material, temp, stem, textures)
                    continue
                # The blend buffer is channels-first; the writer wants channels-last rows. One
                # map at a time, so only one map-sized copy exists at once.
                values = np.ascontiguousarray(maps[planned.map_name])
                write_map(temp, planned.map_name, values, fmt=planned.fmt, normal_convention=options.normal_convention,
                          metadata={**metadata, **(map_metadata or {}).get(planned.map_name, {})})
                del values
            except ImageWriteError as exc:
                # Name the file the user asked for, not our temporary one.
                raise ImageWriteError(str(exc).replace(str(temp), str(target))) from None
        for name, target in targets.items():
            os.replace(temps[name], target)
    except OSError as exc:
        raise ImageWriteError(f"{exc.filename or target}: cannot write: {exc.strerror or exc}") from None
    finally:
        for temp in temps.values():
            if temp.exists():
                temp.unlink()


def pass_grids(generator: Generator, height: int, width: int, *, maps: Sequence[str] = MAP_NAMES,
               scales: Sequence[int] = (1,), tile: int | None = None, overlap: int | None = None,
               seamless: bool = False) -> tuple[TileGrid, ...]:
    """The tile grid of each pass of :func:`estimate_maps`: the full-resolution one, then one per coarser scale.

    Coarse passes only refine the normals, so without ``"normal"`` in ``maps`` there is only
    the full-resolution pass whatever ``scales`` says.

    Raises:
        InputError: invalid tile settings or scales.
    """
    try:
        scales = check_scales(scales)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    if "normal" not in maps:
        scales = (1,)
    size, lap = tile_settings(generator, tile, overlap)
    return tuple(plan_tiles(h, w, tile=size, overlap=lap, multiple_of=generator.contract.input.multiple_of,
                            seamless=seamless) for h, w in pyramid_shapes(height, width, scales))


def _run_pass(generator: Generator, image: np.ndarray, grid: TileGrid, maps: Sequence[str], *, batch: int,
              flips: int, on_tile: Callable[[int, int], None] | None,
              light: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
              level: bool = False) -> dict[str, np.ndarray]:
    """One tiled pass over ``image`` (preprocessed in place): ``{map: (H, W, C)}`` as :func:`estimate_maps` returns.

    ``light`` computes a light model's light channels per tile (``tiled_inference``'s ``extra``);
    ``level`` levels the tiles against each other (``tiled_inference``'s ``level``), every map's
    channels but the normals': levelled normals came out slightly worse on flat materials (per-tile
    tilts where there were none), and the network's normals showed no tile grid to remove."""
    channels, scale, offset = output_affine(generator.contract, maps)
    scale4, offset4 = scale[None, :, None, None], offset[None, :, None, None]

    def infer(batch_in: np.ndarray) -> np.ndarray:
        try:
            raw = generator.infer(batch_in)
        except Exception as exc:
            if not type(exc).__module__.startswith("onnxruntime"):
                raise
            reason = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            raise ModelError(f"{generator.path}: inference failed: {type(exc).__name__}: {reason}") from None
        selected = np.take(raw, channels, axis=1)  # C-contiguous, unlike raw[:, channels]
        selected *= scale4
        selected += offset4
        return selected

    normal = None
    if "normal" in maps:
        start = sum(MAPS[name].channels for name in MAP_NAMES[:MAP_NAMES.index("normal")] if name in maps)
        normal = slice(start, start + MAPS["normal"].channels)
    generator.preprocess(image)
    vector = slice(3, 5) if generator.contract.input.light_channels else None
    stack = tiled_inference(image, grid, flip_averaged(infer, flips, normal, vector), out_channels=len(channels),
                            batch=batch, on_tile=on_tile, extra=light,
                            level=[c for c in range(len(channels)) if normal is None or not normal.start <= c < normal.stop]
                            if level else False)
    return finish_maps(stack, maps)


def estimate_maps(
    generator: Generator,
    image: np.ndarray,
    *,
    maps: Sequence[str] = MAP_NAMES,
    tile: int | None = None,
    overlap: int | None = None,
    batch: int = 1,
    seamless: bool = False,
    flips: int = 1,
    scales: Sequence[int] = (1,),
    on_tile: Callable[[int, int], None] | None = None,
    flash: FlashEstimate | str | None = "auto",
    level: bool | None = None,
) -> tuple[dict[str, np.ndarray], TileGrid]:
    """Run the generator over one photo in tiles: the maps, in the conventions.

    Args:
        generator: a loaded generator.
        image: ``(H, W, 3)`` float32 linear sRGB (as ``io.read_image`` returns it). It is
            overwritten (preprocessed in place) to save a photo-sized copy.
        maps: the model maps to estimate, of ``conventions.MAP_NAMES`` (others are not
            accumulated); :func:`model_maps_for` gives those a set of output maps needs.
        tile, overlap: see :func:`tile_settings`.
        batch: tiles per onnxruntime call.
        seamless: wrap-around padding (tileable maps).
        flips: average each tile's maps over this many flipped/transposed copies
            (:mod:`surfacenet_cli.symmetry`; 1, 2, 4 or 8, at that many times the compute).
        scales: ``(1,)`` (one pass), or increasing integers from 1 such as ``(1, 2, 4)``: the
            model also runs on the photo area-averaged down by each further scale, and the
            normals of all passes are blended as a Laplacian pyramid of slopes (fine detail
            from the full-resolution pass, coarse bands from the coarse passes; see
            :mod:`surfacenet_cli.multiscale`). The other maps are the full-resolution pass's.
            Without normals in ``maps`` there is one pass.
        on_tile: progress callback ``on_tile(done, total)``, over the tiles of all passes.
        flash: for a model with light channels (:mod:`surfacenet_cli.light`), where the photo's
            flash is: ``"auto"`` estimates it (:func:`light.estimate_flash`), ``None`` gives the
            model "light unknown"; ignored by models without them.
        level: level neighbouring tiles against each other where they overlap before the blend
            (:mod:`surfacenet_cli.tiling`, *Levelling*), removing a per-tile level grid from the
            diffuse, roughness and specular maps (not the normals); ``None``: the model's advice
            (``contract.tile_level``).

    Returns:
        ``({map: (H, W, C) float32}, grid)``: the maps (views of one channels-first buffer:
        clipped to range, unit normals) and the full-resolution pass's tile grid
        (:func:`pass_grids` gives every pass's).

    Raises:
        ModelError: onnxruntime failed on a tile.
        InputError: invalid tile settings, flip count or scales.
        ValueError: a map that is not a model map (a derived one).
    """
    if flips not in FLIP_COUNTS:
        raise InputError(f"flips must be one of {', '.join(map(str, FLIP_COUNTS))}; got {flips}")
    not_estimated = [name for name in maps if name not in MAPS]
    if not_estimated:
        raise ValueError(f"estimate_maps estimates {', '.join(MAP_NAMES)}, not {', '.join(not_estimated)}; "
                         "derive the others with derive_maps")
    height, width = image.shape[:2]
    grids = pass_grids(generator, height, width, maps=maps, scales=scales, tile=tile, overlap=overlap,
                       seamless=seamless)
    if generator.contract.input.light_channels:
        if isinstance(flash, str):
            if flash != "auto":
                raise InputError(f"flash must be 'auto', None or a FlashEstimate, got {flash!r}")
            flash = estimate_flash(image)
    # The coarse photos come from the linear photo, before it is preprocessed in place: each one
    # area-averages the previous (what a camera of lower resolution would have integrated).
    photos: list[np.ndarray] = []
    for grid in grids[1:]:
        photos.append(area_resize(photos[-1] if photos else image, (grid.height, grid.width)))
    total = sum(grid.count for grid in grids)

    def progress(offset: int) -> Callable[[int, int], None] | None:
        if on_tile is None:
            return None
        return lambda done, _: on_tile(offset + done, total)

    def light(grid: TileGrid) -> Callable[[np.ndarray, np.ndarray], np.ndarray] | None:
        # Computed per tile, at the pixel centres of this pass in photo pixels: a photo-sized
        # stack of them would cost 12 bytes a pixel. A coarse pixel's centre is where the area
        # average of the photo's (linear) channels would put it, so every pass sees exact values.
        if not generator.contract.input.light_channels:
            return None
        sy, sx = height / grid.height, width / grid.width
        return lambda rows, cols: light_field(flash, (rows + 0.5) * sy, (cols + 0.5) * sx)

    if level is None:
        level = generator.contract.tile_level
    out = _run_pass(generator, image, grids[0], maps, batch=batch, flips=flips, on_tile=progress(0),
                    light=light(grids[0]), level=level)
    if len(grids) > 1:
        levels = [out["normal"]]
        done = grids[0].count
        for photo, grid in zip(photos, grids[1:], strict=True):
            levels.append(_run_pass(generator, photo, grid, ("normal",), batch=batch, flips=flips,
                                    on_tile=progress(done), light=light(grid), level=level)["normal"])
            done += grid.count
        del photos
        blend_normals(levels, wrap=seamless, out=out["normal"])
    return out, grids[0]


def capture_image(
    entry: InputEntry,
    generator: Generator,
    options: CaptureOptions,
    *,
    on_tile: Callable[[int, int], None] | None = None,
) -> CaptureRecord:
    """Capture one photo: read, tile through the model, blend, derive, write its maps.

    Args:
        entry: from :func:`collect_inputs` (an entry with ``error`` raises it as InputError).
        generator: from :func:`surfacenet_cli.session.load_generator`.
        options: the run's settings.
        on_tile: progress callback ``on_tile(done, total)`` over this photo's tiles.

    Returns:
        A record with status ``ok`` or ``skipped``.

    Raises:
        InputError, ImageReadError, ImageWriteError, ModelError: with a one-line message naming
            the file. Nothing is written in that case.
    """
    start = time.perf_counter()
    if entry.path is None:
        raise InputError(entry.error or f"{entry.source}: unusable input")
    check_options(options)
    planned = planned_outputs(entry.path, options)
    outputs = {key: str(out.path) for key, out in planned.items()}
    if options.skip_existing and all(out.path.is_file() for out in planned.values()):
        return CaptureRecord(entry.source, "skipped", outputs, time.perf_counter() - start, scales=options.scales)
    _check_writable(options.output_dir if options.output_dir is not None else entry.path.parent, entry.source)

    image = read_image(entry.path, max_pixels=options.max_pixels)
    height, width = image.shape[:2]
    refining = None
    if options.refine:
        # Imported here: only --refine needs torch (the capture path stays numpy-only).
        from .refine import flash_for_refine, sheet_in_photo

        if sheet_in_photo(image):
            return _refine_with_sheet(entry, generator, options, start)
        refining = (np.array(image), flash_for_refine(image, entry.source))
    flash = None
    if generator.contract.input.light_channels and options.light == "auto":
        flash = refining[1] if refining is not None else estimate_flash(image)
    wanted = MAP_NAMES if refining is not None else model_maps_for(all_maps(options))
    try:
        model_maps, grid = estimate_maps(generator, image, maps=wanted, tile=options.tile,
                                         overlap=options.overlap, batch=options.batch, seamless=options.seamless,
                                         flips=options.flips, scales=options.scales, on_tile=on_tile, flash=flash,
                                         level=options.level)
    except ModelError as exc:
        raise ModelError(f"{exc} (on {entry.source})") from None
    del image
    refined = None
    if refining is not None:
        from .refine import refine_maps

        result = refine_maps(refining[0], model_maps, refining[1])
        del refining
        model_maps = result.maps
        refined = {"flash_from": "estimate", "rmse_start": round(result.rmse_start, 5), "rmse": round(result.rmse, 5),
                   "iterations": result.iterations, "seconds": round(result.seconds, 3)}
    maps, map_metadata = derive_maps(model_maps, all_maps(options), seamless=options.seamless)
    del model_maps
    metadata = {
        "model": generator.name,
        "model_version": generator.contract.version,
        "model_sha256": generator.sha256,
        "source": entry.path.name,
        "seamless": options.seamless,
        "tile": f"{grid.rows.tile}x{grid.cols.tile}",
        "overlap": grid.rows.overlap,
        "flips": options.flips,
        "surfacenet_version": __version__,
    }
    grids = pass_grids(generator, height, width, maps=model_maps_for(all_maps(options)), scales=options.scales,
                       tile=options.tile, overlap=options.overlap, seamless=options.seamless)
    if len(grids) > 1:
        # Only for multi-scale runs: a default run's files stay byte-identical to earlier versions'.
        metadata["scales"] = ",".join(map(str, options.scales))
    if (options.level if options.level is not None else generator.contract.tile_level):
        metadata["level_tiles"] = True  # likewise only when the tiles were levelled
    found = None
    if generator.contract.input.light_channels:
        found = None if flash is None else {k: round(float(v), 2) for k, v in dataclasses.asdict(flash).items()}
        metadata["flash"] = "none" if found is None else ",".join(f"{k}={v}" for k, v in found.items())
    if refined is not None:
        metadata["refine"] = f"rmse {refined['rmse_start']} -> {refined['rmse']} (flash: {refined['flash_from']})"
    write_outputs(maps, planned, options, metadata, map_metadata, stem=entry.path.stem)
    return CaptureRecord(entry.source, "ok", outputs, time.perf_counter() - start,
                         width=width, height=height, tiles=sum(g.count for g in grids), scales=options.scales,
                         flash=found, refine=refined)


def _refine_with_sheet(entry: InputEntry, generator: Generator, options: CaptureOptions, start: float) -> CaptureRecord:
    """``--refine`` on a photo of the marker sheet: a one-photo ``capture-set`` named by the photo's stem."""
    from .capture_set import SetOptions, capture_set

    out = options if options.output_dir is not None else dataclasses.replace(options, output_dir=entry.path.parent)
    record = capture_set([entry.path], generator, SetOptions(output=out, name=entry.path.stem))
    fit = record.fit
    height, width = fit["resolution"]
    return CaptureRecord(entry.source, "ok", dict(record.outputs), time.perf_counter() - start,
                         width=width, height=height, scales=options.scales,
                         refine={"flash_from": "marker-sheet", "rmse_start": fit["rmse_start"], "rmse": fit["rmse"],
                                 "iterations": fit["iterations"], "seconds": fit["seconds"]})

