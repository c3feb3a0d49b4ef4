"""``surfacenet synth``: write random procedural materials and a contact sheet."""

from __future__ import annotations

import os
import sys

import click

from ..errors import SurfaceNetError
from ..training.procedural import family_names, generate_material

__all__ = ["synth"]


@click.command("synth")
@click.option("-n", "count", type=click.IntRange(min=1), required=True, help="Number of materials.")
@click.option("-o", "--output", "output", type=click.Path(file_okay=False), required=True,
              help="Output folder (one sub-folder per material).")
@click.option("--size", type=click.IntRange(min=16), default=256, show_default=True, help="Map side in pixels.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the first material; material i uses seed + i.")
@click.option("--family", "families", type=click.Choice(family_names()), multiple=True,
              help="Restrict to these families (repeatable; cycled in order). Default: all, with mixing.")
@click.option("--mix-probability", type=click.FloatRange(0.0, 1.0), default=None,
              help="Chance of mixing a second family in (default 0.25 without --family, 0 with it).")
@click.option("--sheet-rows", type=click.IntRange(min=0), default=24, show_default=True,
              help="Materials shown in contact_sheet.png (0 = no sheet; the sheet's renders need torch).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar.")
def synth(count: int, output: str, size: int, seed: int, families: tuple[str, ...],
          mix_probability: float | None, sheet_rows: int, quiet: bool) -> None:
    """Write N random materials to OUTPUT/<index>_<family>/ (diffuse, normal, roughness,
    specular and height PNGs plus material.json), an index.json and a contact_sheet.png."""
    from tqdm import tqdm

    from ..training.procedural.files import contact_sheet, write_json, write_material, write_png

    try:
        os.makedirs(output, exist_ok=True)
    except OSError as exc:
        raise click.ClickException(f"{output}: cannot create the output folder ({exc.strerror or exc})") from None
    index, shown, labels = [], [], []
    bar = tqdm(total=count, unit="mat", file=sys.stderr, disable=quiet or not sys.stderr.isatty())
    try:
        for i in range(count):
            family = families[i % len(families)] if families else None
            material = generate_material(seed + i, size, family, mix_probability=mix_probability)
            name = f"{i:05d}_{material.family}"
            write_material(os.path.join(output, name), material)
            index.append({"folder": name, "family": material.family, "mixed_with": material.mixed_with,
                          "seed": material.seed, "height_scale": material.height_scale})
            if len(shown) < sheet_rows:
                shown.append(material)
                labels.append(name + (f"+{material.mixed_with}" if material.mixed_with else ""))
            bar.update(1)
        bar.close()
        write_json(os.path.join(output, "index.json"), {"size": size, "materials": index})
        if shown:
            write_png(os.path.join(output, "contact_sheet.png"), contact_sheet(shown, labels))
    except SurfaceNetError as exc:
        raise click.ClickException(str(exc)) from None
    except OSError as exc:
        raise click.ClickException(f"{output}: {exc.strerror or exc}") from None
    finally:
        bar.close()
