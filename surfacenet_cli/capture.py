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

Outputs (:func:`output_paths`)
    ``{stem}_{map}.{ext}`` in the output folder, or beside the photo without one. Existing files
    are replaced (atomically) unless ``skip_existing`` is set, in which case a photo whose
    requested maps *all* exist already is skipped; if only some exist, all are recomputed. Two
    photos of one batch that would write the same file (``a.jpg`` and ``a.png`` in one folder,
    or ``x/a.jpg`` and ``y/a.jpg`` into one output folder), or a photo whose output would
    overwrite another photo of the batch, are reported as failed instead of overwriting each
    other (:func:`find_conflicts`; the first one in sorted order wins).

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

import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from . import __version__
from .conventions import DEFAULT_NORMAL_CONVENTION, MAP_NAMES, MAPS, output_filename
from .errors import ImageWriteError, InputError, ModelError
from .io import get_format, is_readable_image, read_image, remove_stale_partials, temp_path, write_map
from .session import Generator, finish_maps, output_affine
from .symmetry import FLIP_COUNTS, flip_averaged
from .tiling import TileGrid, plan_tiles, tiled_inference

__all__ = [
    "InputEntry",
    "CaptureOptions",
    "CaptureRecord",
    "parse_maps",
    "parse_shard",
    "collect_inputs",
    "shard_entries",
    "output_paths",
    "find_conflicts",
    "output_folders",
    "remove_interrupted_writes",
    "tile_settings",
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
        maps: maps to write, any subset of ``conventions.MAP_NAMES``.
        fmt: an :data:`surfacenet_cli.io.FORMATS` key.
        output_dir: folder for all outputs; ``None``: beside each photo.
        tile, overlap: tiling; ``None``: the model's advice (see :func:`tile_settings`).
        batch: tiles per onnxruntime call.
        flips: average each tile over this many flipped/transposed copies (1, 2, 4, 8).
        seamless: treat photos as tileable (wrap padding).
        normal_convention: ``opengl`` or ``directx`` (normal map files only).
        max_pixels: largest photo (width * height); ``None``: the reader's default.
        skip_existing: skip a photo whose requested maps all exist.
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
        tiles: tiles run through the model.
    """

    input: str
    status: str
    outputs: Mapping[str, str] = field(default_factory=dict)
    seconds: float = 0.0
    error: str | None = None
    width: int = 0
    height: int = 0
    tiles: int = 0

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
        }


def parse_maps(text: str) -> tuple[str, ...]:
    """``"normal,diffuse"`` -> maps in canonical order; raises ``ValueError`` listing valid names."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ValueError(f"no map given; valid maps: {', '.join(MAP_NAMES)}")
    unknown = [n for n in names if n not in MAPS]
    if unknown:
        raise ValueError(f"unknown map {unknown[0]!r}; valid maps: {', '.join(MAP_NAMES)}")
    return tuple(n for n in MAP_NAMES if n in names)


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
    for name in MAP_NAMES:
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


def find_conflicts(entries: Sequence[InputEntry], options: CaptureOptions) -> dict[str, str]:
    """Entries that would overwrite another entry's outputs or input: ``{source: reason}``.

    Checked over the whole batch before sharding, so every shard reaches the same verdict.
    """
    valid = sorted((e for e in entries if e.path is not None), key=_sort_key)
    inputs = {os.path.realpath(e.path): e.source for e in valid}
    owner: dict[str, str] = {}
    conflicts: dict[str, str] = {}
    for entry in valid:
        for out in output_paths(entry.path, options.maps, options.fmt, options.output_dir).values():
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
            for out in output_paths(entry.path, options.maps, options.fmt, options.output_dir).values():
                owner[os.path.realpath(out)] = entry.source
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


def _write_all(maps: Mapping[str, np.ndarray], targets: Mapping[str, Path], options: CaptureOptions,
               metadata: Mapping[str, Any]) -> None:
    """Write every map to a hidden temporary file, then rename them all; on failure remove the temps."""
    for target in targets.values():
        # Checked before anything is written: a rename onto a folder would fail half-way.
        if target.is_dir():
            raise ImageWriteError(f"{target}: a folder of that name exists")
    temps: dict[str, Path] = {}
    try:
        for name, target in targets.items():
            temp = Path(temp_path(target, "partial"))
            temps[name] = temp
            try:
                # The blend buffer is channels-first; the writer wants channels-last rows. One
                # map at a time, so only one map-sized copy exists at once.
                values = np.ascontiguousarray(maps[name])
                write_map(temp, name, values, fmt=options.fmt, normal_convention=options.normal_convention,
                          metadata=metadata)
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
    on_tile: Callable[[int, int], None] | None = None,
) -> tuple[dict[str, np.ndarray], TileGrid]:
    """Run the generator over one photo in tiles: the maps, in the conventions.

    Args:
        generator: a loaded generator.
        image: ``(H, W, 3)`` float32 linear sRGB (as ``io.read_image`` returns it). It is
            overwritten (preprocessed in place) to save a photo-sized copy.
        maps: the maps to estimate (others are not accumulated).
        tile, overlap: see :func:`tile_settings`.
        batch: tiles per onnxruntime call.
        seamless: wrap-around padding (tileable maps).
        flips: average each tile's maps over this many flipped/transposed copies
            (:mod:`surfacenet_cli.symmetry`; 1, 2, 4 or 8, at that many times the compute).
        on_tile: progress callback ``on_tile(done, total)``.

    Returns:
        ``({map: (H, W, C) float32}, grid)``: the maps (views of one channels-first buffer:
        clipped to range, unit normals) and the tile grid used.

    Raises:
        ModelError: onnxruntime failed on a tile.
        InputError: invalid tile settings or flip count.
    """
    if flips not in FLIP_COUNTS:
        raise InputError(f"flips must be one of {', '.join(map(str, FLIP_COUNTS))}; got {flips}")
    height, width = image.shape[:2]
    size, lap = tile_settings(generator, tile, overlap)
    grid = plan_tiles(height, width, tile=size, overlap=lap, multiple_of=generator.contract.input.multiple_of,
                      seamless=seamless)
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
    stack = tiled_inference(image, grid, flip_averaged(infer, flips, normal), out_channels=len(channels),
                            batch=batch, on_tile=on_tile)
    return finish_maps(stack, maps), grid


def capture_image(
    entry: InputEntry,
    generator: Generator,
    options: CaptureOptions,
    *,
    on_tile: Callable[[int, int], None] | None = None,
) -> CaptureRecord:
    """Capture one photo: read, tile through the model, blend, write its maps.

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
    targets = output_paths(entry.path, options.maps, options.fmt, options.output_dir)
    outputs = {name: str(p) for name, p in targets.items()}
    if options.skip_existing and all(p.is_file() for p in targets.values()):
        return CaptureRecord(entry.source, "skipped", outputs, time.perf_counter() - start)
    _check_writable(options.output_dir if options.output_dir is not None else entry.path.parent, entry.source)

    image = read_image(entry.path, max_pixels=options.max_pixels)
    height, width = image.shape[:2]
    try:
        maps, grid = estimate_maps(generator, image, maps=options.maps, tile=options.tile, overlap=options.overlap,
                                   batch=options.batch, seamless=options.seamless, flips=options.flips,
                                   on_tile=on_tile)
    except ModelError as exc:
        raise ModelError(f"{exc} (on {entry.source})") from None
    del image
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
    _write_all(maps, targets, options, metadata)
    return CaptureRecord(entry.source, "ok", outputs, time.perf_counter() - start,
                         width=width, height=height, tiles=grid.count)

