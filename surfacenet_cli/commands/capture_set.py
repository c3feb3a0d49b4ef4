"""``surfacenet capture-set``: one material from several flash photos (the fitting core; needs ``[fit]``).

Parses options, calls :func:`surfacenet_cli.capture_set.capture_set`, drives the progress bar and
sets the exit code: 0 done, 1 bad input (one line on stderr naming the file, nothing written),
2 usage error. The fit's summary is one line on stderr; ``--json`` prints the record on stdout.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from ..conventions import DEFAULT_WORKFLOW, OUTPUT_MAP_NAMES, WORKFLOWS
from ..io import FORMATS
from .capture import _WORKFLOW_HELP, _maps_option, _material_option, _one_line, _stderr_is_terminal


def _pair(ctx: click.Context, param: click.Parameter, value: str | None) -> tuple[float, float]:
    if value is None:
        return (0.0, 0.0)
    try:
        x, y = (float(v) for v in value.split(","))
    except ValueError:
        raise click.BadParameter(f"expected X,Y in mm (e.g. 10,0), got {value!r}") from None
    return (x, y)


@click.command("capture-set", context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("paths", nargs=-1, required=True, metavar="PHOTOS...")
@click.option("-o", "--output", "output_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder for the maps and NAME.fit.json (created if missing).")
@click.option("--name", default=None, help="The material's name (file stem). Default: the folder's name or the "
                                           "first photo's stem.")
@click.option("--sheet", "sheet", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="sheet.json of the printed marker sheet. Default: the sheet 'surfacenet marker-sheet' prints.")
@click.option("--fov", "fov_deg", type=float, default=None,
              help="Field of view across the photo's long side, in degrees, for photos without an EXIF "
                   "35 mm-equivalent focal length (default then: 69, a phone's main camera).")
@click.option("--flash-offset", "flash_offset", default=None, callback=_pair, metavar="X,Y",
              help="Where the flash sits from the lens in mm, X to the photo's right, Y to its top "
                   "(default 0,0: at the lens).")
@click.option("--paper-albedo", type=float, default=None,
              help="The marker sheet paper's diffuse albedo, the exposure reference (default 0.85: white office "
                   "paper).")
@click.option("--resolution", type=click.IntRange(min=64, max=8192), default=None,
              help="Side of the maps in pixels (marker sheet). Default: the window's size in the most frontal photo.")
@click.option("--maps", "maps", default=None, callback=_maps_option, metavar="NAME[,NAME...]",
              help=f"Comma-separated maps to write, from: {', '.join(OUTPUT_MAP_NAMES)}.")
@click.option("--workflow", type=click.Choice(tuple(WORKFLOWS)), default=None,
              help=f"A set of maps: {_WORKFLOW_HELP}. Default (without --maps): {DEFAULT_WORKFLOW}.")
@click.option("--material", "materials", default=None, callback=_material_option, metavar="gltf[,mtlx]",
              help="Also write material files beside the maps (gltf, mtlx).")
@click.option("--format", "fmt", type=click.Choice(tuple(FORMATS)), default="png", show_default=True,
              help="png: 8-bit, png16: 16-bit PNG, tiff: 16-bit TIFF, exr: half float, exr32: float.")
@click.option("--model", "model", type=click.Path(dir_okay=True, path_type=Path),
              help="ONNX generator of the start. Default: $SURFACENET_MODEL, else the shipped model.")
@click.option("--seed", type=int, default=0, show_default=True, help="Recorded in fit.json (the fit is deterministic).")
@click.option("--max-pixels", type=click.IntRange(min=1), default=None,
              help="Refuse photos with more pixels (default: $SURFACENET_MAX_PIXELS or 16384x16384).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar and no summary line (errors are still printed).")
@click.option("--json", "as_json", is_flag=True, help="Print the run's record as JSON on stdout.")
def capture_set(paths, output_dir, name, sheet, fov_deg, flash_offset, paper_albedo, resolution, maps, workflow,
                materials, fmt, model, seed, max_pixels, quiet, as_json) -> None:
    """Fit one material to several flash photos of one flat surface.

    PHOTOS are photos of the printed marker sheet (surfacenet marker-sheet) laid on the material, or
    one folder of photos already rectified to the window with a cameras.json beside them. Writes
    the maps (as capture does: --maps, --workflow, --material, --format) and NAME.fit.json: per
    photo the camera, the flash, the exposure, the re-render RMSE, and whether it was left out.
    """
    from tqdm import tqdm

    from ..capture import CaptureOptions, check_options, select_maps
    from ..capture_set import SetOptions
    from ..capture_set import capture_set as run
    from ..errors import InputError, SurfaceNetError
    from ..io import remove_stale_partials
    from ..session import load_generator, resolve_model_path

    output = CaptureOptions(maps=select_maps(maps, workflow), fmt=fmt, output_dir=output_dir,
                            max_pixels=max_pixels, materials=materials)
    try:
        check_options(output)
    except InputError as exc:
        raise click.UsageError(str(exc)) from None
    options = SetOptions(output=output, name=name, sheet=sheet, fov_deg=fov_deg, flash_offset_mm=flash_offset,
                         paper_albedo=paper_albedo, resolution=resolution, seed=seed)
    show = not quiet and _stderr_is_terminal()
    bar = tqdm(total=0, desc="fit", unit="step", disable=not show, file=sys.stderr, leave=False)

    def on_step(done: int, total: int, loss: float) -> None:
        if bar.total != total:
            bar.reset(total=total)
        bar.n = done
        bar.set_postfix_str(f"loss {loss:.4f}", refresh=False)
        bar.refresh()

    def on_skip(message: str) -> None:
        tqdm.write(f"warning: {message}", file=sys.stderr)

    def on_stage(message: str) -> None:
        if not quiet and not show:
            click.echo(f"surfacenet capture-set: {message}", err=True)

    try:
        model_path, _ = resolve_model_path(model)
        generator = load_generator(model_path)
        if output_dir.is_dir():
            remove_stale_partials(output_dir)
        record = run(paths, generator, options, on_skip=on_skip, on_stage=on_stage, on_step=on_step)
    except SurfaceNetError as exc:
        bar.close()
        click.echo(f"error: {_one_line(str(paths[0]), str(exc))}", err=True)
        if as_json:
            click.echo(json.dumps({"status": "error", "error": str(exc)}))
        sys.exit(1)
    except MemoryError:
        bar.close()
        click.echo("error: out of memory (try a smaller --resolution)", err=True)
        sys.exit(1)
    bar.close()
    used = [p for p in record.photos if not p.get("excluded")]
    left = [p for p in record.photos if p.get("excluded")]
    if not quiet:
        fit = record.fit
        line = (f"surfacenet capture-set: {record.name}: {len(used)} photos fitted in {fit['iterations']} steps, "
                f"{record.seconds:.0f} s; re-render RMSE {fit['rmse_start']:.4f} (start) -> {fit['rmse']:.4f}")
        if left:
            line += "; left out: " + ", ".join(f"{Path(p['file']).name} ({p['reason']})" for p in left)
        click.echo(line, err=True)
    if as_json:
        click.echo(json.dumps(record.to_json(), ensure_ascii=False))
