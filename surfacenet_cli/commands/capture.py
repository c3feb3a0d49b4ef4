"""``surfacenet capture``: photos in, SVBRDF maps out (onnxruntime, no torch).

Parses options, loads the model once, loops over the inputs calling
:func:`surfacenet_cli.capture.capture_image`, drives the progress bars and sets the exit code:
0 every input done (or skipped), 1 some input failed (the others are still processed), 2 usage
error. A failure is one line on stderr naming the file and the reason, never a traceback.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from ..conventions import DEFAULT_WORKFLOW, NORMAL_CONVENTIONS, OUTPUT_MAP_NAMES, WORKFLOWS
from ..io import FORMATS
from ..light import LIGHT_MODES

_WORKFLOW_HELP = "; ".join(f"{name}: {','.join(maps)}" for name, maps in WORKFLOWS.items())


def _maps_option(ctx: click.Context, param: click.Parameter, value: str | None) -> tuple[str, ...] | None:
    from ..capture import parse_maps

    if value is None:
        return None
    try:
        return parse_maps(value)
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None


def _material_option(ctx: click.Context, param: click.Parameter, value: str | None) -> tuple[str, ...]:
    from ..material_files import parse_materials

    try:
        return parse_materials(value or "")
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None


def _shard_option(ctx: click.Context, param: click.Parameter, value: str | None) -> tuple[int, int] | None:
    from ..capture import parse_shard

    if value is None:
        return None
    try:
        return parse_shard(value)
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None


def _scales_option(ctx: click.Context, param: click.Parameter, value: str) -> tuple[int, ...]:
    from ..multiscale import parse_scales

    try:
        return parse_scales(value)
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None


def _stderr_is_terminal() -> bool:
    return sys.stderr.isatty()


def _one_line(source: str, message: str) -> str:
    message = " ".join(message.split("\n")).strip()
    return message if source in message else f"{source}: {message}"


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("paths", nargs=-1, required=True, metavar="PATH...")
@click.option("-o", "--output", "output_dir", type=click.Path(file_okay=False, path_type=Path),
              help="Folder for the maps (created if missing). Default: beside each photo.")
@click.option("-r", "--recursive", is_flag=True, help="Look for images in subfolders of folders.")
@click.option("--maps", "maps", default=None, callback=_maps_option, metavar="NAME[,NAME...]",
              help=f"Comma-separated maps to write, from: {', '.join(OUTPUT_MAP_NAMES)}. With --workflow: "
                   "added to the workflow's maps.")
@click.option("--workflow", type=click.Choice(tuple(WORKFLOWS)), default=None,
              help=f"A set of maps: {_WORKFLOW_HELP}. Default (without --maps): {DEFAULT_WORKFLOW}.")
@click.option("--material", "materials", default=None, callback=_material_option, metavar="gltf[,mtlx]",
              help="Also write material files beside the maps: gltf ({stem}.gltf, glTF 2.0), mtlx ({stem}.mtlx, "
                   "MaterialX). Adds the maps they reference; with --format tiff/exr/exr32 also 8-bit PNGs of "
                   "those maps, which the files reference (glTF textures are PNG or JPEG).")
@click.option("--format", "fmt", type=click.Choice(tuple(FORMATS)), default="png", show_default=True,
              help="png: 8-bit, png16: 16-bit PNG, tiff: 16-bit TIFF, exr: half float, exr32: float.")
@click.option("--model", "model", type=click.Path(dir_okay=True, path_type=Path),
              help="ONNX generator. Default: $SURFACENET_MODEL, else the shipped surfacenet-compact.onnx.")
@click.option("--tile", type=click.IntRange(min=8), default=None,
              help="Tile side in pixels (default: the model's advice).")
@click.option("--overlap", type=click.IntRange(min=0), default=None,
              help="Tile overlap in pixels, at most half the tile (default: the model's advice).")
@click.option("--level-tiles/--no-level-tiles", "level", default=None,
              help="Level neighbouring tiles against each other where they overlap before blending them: "
                   "removes a grid of per-tile levels (one roughness per tile) from the maps. Default: the "
                   "model's advice (on for models exported with --tile-level).")
@click.option("--batch", type=click.IntRange(min=1), default=1, show_default=True,
              help="Tiles per onnxruntime call.")
@click.option("--flips", type=click.Choice(["1", "2", "4", "8"]), default="1", show_default=True,
              help="Average each tile's maps over this many flipped/transposed copies (N times slower; "
                   "slightly lower error).")
@click.option("--scales", default="1", show_default=True, callback=_scales_option, metavar="1[,S...]",
              help="Multi-scale normals: also run the model on the photo area-averaged down by each S "
                   "(e.g. 1,2,4) and blend the normals as a pyramid (fine detail from the full-resolution "
                   "pass, broad relief from the coarse ones); the other maps stay full resolution. For relief "
                   "much wider than the model's training material. Costs about 1/S² more per scale.")
@click.option("--light", type=click.Choice(LIGHT_MODES), default="auto", show_default=True,
              help="For models that take the flash's position (light channels): auto finds the flash in "
                   "each photo from its highlight and falloff; none tells the model the light is unknown "
                   "(photos under daylight or lamps, or when --json shows a wrong flash). Other models ignore it.")
@click.option("--refine", is_flag=True,
              help="Refine the network's maps against the photo itself (needs a flash photo and the [fit] extra): "
                   "the diffuse follows the photo, the roughness and specular levels are corrected, the normals "
                   "stay the network's. A photo of the marker sheet is fitted as a one-photo capture-set.")
@click.option("--skip-existing", is_flag=True,
              help="Skip a photo whose requested maps all exist (resume a batch). Default: replace them.")
@click.option("--shard", callback=_shard_option, metavar="I/N",
              help="Process only shard I of N (0 <= I < N) of the sorted batch.")
@click.option("--threads", type=click.IntRange(min=0), default=0, show_default=True,
              help="onnxruntime threads (0: all cores).")
@click.option("--seamless", is_flag=True, help="Treat photos as tileable textures: the maps tile too.")
@click.option("--normal-convention", type=click.Choice(NORMAL_CONVENTIONS), default="opengl",
              show_default=True, help="directx flips the normal map's green channel.")
@click.option("--max-pixels", type=click.IntRange(min=1), default=None,
              help="Refuse photos with more pixels (default: $SURFACENET_MAX_PIXELS or 16384x16384).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bars (errors are still printed).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON record per input on stdout.")
def capture(paths, output_dir, recursive, maps, workflow, materials, fmt, model, tile, overlap, level, batch, flips,
            scales,
            light, refine, skip_existing, shard, threads, seamless, normal_convention, max_pixels, quiet,
            as_json) -> None:
    """Estimate diffuse, normal, roughness and specular maps from photos of flat surfaces.

    PATH is an image file, a folder of images, or - to read paths from stdin (one per line).
    Each photo X.jpg gives X_diffuse.png, X_normal.png, X_roughness.png and X_specular.png;
    --workflow metal-rough gives X_basecolor, X_metallic, X_roughness, X_normal and X_orm
    (R occlusion = 1, G roughness, B metallic) instead, and --maps height adds a height map
    integrated from the normals (16-bit PNG or float EXR, its scale in the file's metadata).
    --material gltf,mtlx adds X.gltf and X.mtlx, materials that reference the maps.
    """
    from tqdm import tqdm

    from ..capture import (
        CaptureOptions,
        CaptureRecord,
        capture_image,
        check_options,
        collect_inputs,
        find_conflicts,
        remove_interrupted_writes,
        select_maps,
        shard_entries,
        tile_settings,
    )
    from ..errors import InputError, SurfaceNetError
    from ..session import load_generator, resolve_model_path

    show_progress = not quiet and _stderr_is_terminal()
    failures: list[str] = []

    def report(line: str) -> None:
        tqdm.write(f"error: {line}", file=sys.stderr)

    def emit(record: CaptureRecord) -> None:
        if as_json:
            click.echo(json.dumps(record.to_json(), ensure_ascii=False))
            sys.stdout.flush()

    try:
        entries = collect_inputs(paths, recursive=recursive, stdin=sys.stdin)
    except InputError as exc:
        raise click.UsageError(str(exc)) from None
    if not entries:
        # Only possible with `-` and an empty stdin: like `xargs -r`, nothing to do is success.
        if not quiet:
            click.echo("surfacenet capture: nothing to capture (no paths on stdin)", err=True)
        return
    options = CaptureOptions(maps=select_maps(maps, workflow), fmt=fmt, output_dir=output_dir, tile=tile, overlap=overlap,
                             batch=batch, flips=int(flips), seamless=seamless, normal_convention=normal_convention,
                             max_pixels=max_pixels, skip_existing=skip_existing, materials=materials, scales=scales,
                             light=light, refine=refine, level=level)
    try:
        check_options(options)
    except InputError as exc:
        raise click.UsageError(str(exc)) from None
    conflicts = find_conflicts(entries, options)
    if shard is not None:
        entries = shard_entries(entries, *shard)

    def fail_all(message: str) -> None:
        click.echo(f"error: {message}", err=True)
        for entry in entries:
            emit(CaptureRecord(entry.source, "error", error=message, scales=options.scales))
        sys.exit(1)

    try:
        model_path, _ = resolve_model_path(model)
        generator = load_generator(model_path, threads=threads or None)
        if refine:
            from ..capture_set import require_fit

            require_fit()  # torch missing: say so once, before any photo
    except SurfaceNetError as exc:
        fail_all(str(exc))
    try:
        tile_settings(generator, tile, overlap)
    except InputError as exc:
        raise click.BadParameter(str(exc), param_hint="--overlap") from None
    # Only when some input exists: a run whose every path is missing leaves no empty folder behind.
    if output_dir is not None and any(entry.path is not None for entry in entries):
        try:
            output_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            fail_all(f"{output_dir}: cannot create the output folder: {exc.strerror or exc}")
    # Before --skip-existing looks at anything: a killed run's partial files go even when every
    # photo is then skipped.
    removed = remove_interrupted_writes(entries, options)
    if removed and not quiet:
        click.echo(f"surfacenet capture: removed {len(removed)} partial file(s) left by an interrupted run", err=True)

    files_bar = tqdm(total=len(entries), desc="photos", unit="photo", disable=not show_progress,
                     file=sys.stderr, position=0)
    tiles_bar = tqdm(total=0, desc="tiles", unit="tile", disable=not show_progress, file=sys.stderr,
                     position=1, leave=False)

    def on_tile(done: int, total: int) -> None:
        if tiles_bar.total != total:
            tiles_bar.reset(total=total)
        tiles_bar.n = done
        tiles_bar.refresh()

    for entry in entries:
        files_bar.set_postfix_str(Path(entry.source).name, refresh=False)
        tiles_bar.reset(total=0)
        try:
            if entry.source in conflicts:
                raise InputError(conflicts[entry.source])
            record = capture_image(entry, generator, options, on_tile=on_tile)
        except SurfaceNetError as exc:
            line = _one_line(entry.source, str(exc))
            record = CaptureRecord(entry.source, "error", error=line, scales=options.scales)
        except MemoryError:
            record = CaptureRecord(entry.source, "error", error=f"{entry.source}: out of memory "
                                   "(try a smaller --tile, --batch or --scales, or a smaller photo)", scales=options.scales)
        except Exception as exc:  # a bug: still one line, naming the exception type, and exit 1
            line = _one_line(entry.source, f"unexpected {type(exc).__name__}: {exc}")
            record = CaptureRecord(entry.source, "error", error=line, scales=options.scales)
        if record.status == "error":
            failures.append(record.error or entry.source)
            report(record.error or entry.source)
        emit(record)
        files_bar.update(1)
    tiles_bar.close()
    files_bar.close()

    if failures:
        if len(entries) > 1:
            click.echo(f"surfacenet capture: {len(failures)} of {len(entries)} inputs failed:", err=True)
            for line in failures:
                click.echo(f"  {line}", err=True)
        sys.exit(1)
