"""``surfacenet fidelity``: how close the renderer is to the des19 reference flash renders."""

from __future__ import annotations

import json
import os
import sys
import tempfile

import click

from ..errors import SurfaceNetError

__all__ = ["fidelity"]


@click.command("fidelity")
@click.option("--data", "data_dir", type=click.Path(file_okay=False), default="../shared/data/des19",
              show_default=True, help="The des19 folder (input/ and gt/ strips).")
@click.option("--iterations", type=click.IntRange(min=1), default=60, show_default=True,
              help="Adam steps of the per-image light fit.")
@click.option("--size", type=click.IntRange(min=8), default=256, show_default=True,
              help="Comparison resolution (maps area-averaged to it).")
@click.option("--ambient/--flash-only", default=None,
              help="Also fit a distant ambient light per image (default: as the global convention says).")
@click.option("--name", "names", multiple=True, help="Only these images (stem; repeatable).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None,
              help="Also write the fits, their spread and the mean to this JSON file.")
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True, help="Torch CPU threads.")
def fidelity(data_dir: str, iterations: int, size: int, ambient: bool | None, names: tuple[str, ...], json_path: str | None, threads: int) -> None:
    """Fit, per des19 image, only the lights' positions and intensities (the flash, and with
    --ambient a distant light's direction and irradiance) under the global conventions; print
    per-image RMSE (8-bit values in [0, 1]), the spread of the fitted lights, and the mean RMSE on
    the last line."""
    from dataclasses import replace

    import torch

    from ..training.fidelity import DEFAULT_CONVENTION, run_fidelity, spread_from_fits

    torch.set_num_threads(threads)

    def show(fit) -> None:
        x, y, z = fit.light
        line = f"{fit.name:28s} rmse {fit.rmse:.4f}  flash ({x:+.3f}, {y:+.3f}, {z:.3f}) I {fit.intensity:6.2f}"
        if fit.ambient is not None:
            dx, dy, dz, e = fit.ambient
            line += f"  ambient dir ({dx:+.2f}, {dy:+.2f}, {dz:.2f}) E {e:.3f}"
        click.echo(line)
        sys.stdout.flush()

    try:
        convention = replace(DEFAULT_CONVENTION, size=size)
        if ambient is not None:
            convention = replace(convention, ambient=ambient)
        report = run_fidelity(data_dir, convention=convention, iterations=iterations, names=names or None,
                              progress=show)
    except SurfaceNetError as exc:
        raise click.ClickException(str(exc)) from None
    spread = spread_from_fits(report.fits, convention)
    click.echo("fitted light spread (mean ± std [min, max]):")
    for key, s in spread.items():
        click.echo(f"  {key:15s} {s['mean']:+.3f} ± {s['std']:.3f}  [{s['min']:+.3f}, {s['max']:+.3f}]")
    if json_path:
        payload = {
            "mean_rmse": report.mean_rmse,
            "fits": [{"name": f.name, "rmse": f.rmse, "light": list(f.light), "intensity": f.intensity,
                      "ambient": list(f.ambient) if f.ambient is not None else None}
                     for f in report.fits],
            "spread": spread,
            "convention": report.convention.__dict__,
        }
        folder = os.path.dirname(os.path.abspath(json_path))
        try:
            with tempfile.NamedTemporaryFile("w", dir=folder, suffix=".tmp", delete=False) as tmp:
                json.dump(payload, tmp, indent=2)
            os.replace(tmp.name, json_path)
        except OSError as exc:
            raise click.ClickException(f"{json_path}: cannot write ({exc.strerror or exc})") from None
    click.echo(f"mean RMSE over {len(report.fits)} images: {report.mean_rmse:.4f}")
