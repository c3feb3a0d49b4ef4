"""``surfacenet render``: relight a material and write a contact sheet [input | 4 maps | renders].

Exit codes: 0 written; 1 an error (one line on stderr, nothing written); 2 usage error.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from ..conventions import NORMAL_CONVENTIONS
from . import import_training


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("maps", nargs=-1, required=True, type=click.Path(path_type=Path), metavar="MAPS...")
@click.option("-o", "--output", "output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Contact sheet to write (.png).")
@click.option("--input", "photo", type=click.Path(dir_okay=False, path_type=Path),
              help="The photo the maps were estimated from, shown first.")
@click.option("--size", type=click.IntRange(min=16, max=4096), default=256, show_default=True,
              help="Side of each tile in pixels.")
@click.option("--flash", type=click.IntRange(0, 5), default=5, show_default=True,
              help="Flash renders: camera + flash over the centre, then the four quadrants.")
@click.option("--natural", type=click.IntRange(0, 16), default=2, show_default=True,
              help="Natural-light renders.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the natural-light scenes.")
@click.option("--normal-convention", type=click.Choice(NORMAL_CONVENTIONS), default="opengl", show_default=True,
              help="Of normal map files that do not say (capture's files do).")
def render(maps, output, photo, size, flash, natural, seed, normal_convention) -> None:
    """Relight a material under flash and natural light; write a contact sheet.

    MAPS is a material folder (diffuse/normal/roughness/specular, basecolor/normal/roughness
    [/metallic], *_Color/*_Normal*/*_Roughness...), a strip, a capture output stem (out/photo for
    out/photo_diffuse.png ...), or the map files themselves.

    \b
    Example:
      surfacenet capture photo.jpg -o out/
      surfacenet render out/photo --input photo.jpg -o preview.png
    """
    from ..errors import SurfaceNetError

    try:
        from .. import io as sio
        from ..colorspace import linear_to_srgb
        preview = import_training("preview", "render")

        preview.check_output(output)
        material = preview.load_maps_for_preview(maps, normal_convention=normal_convention)
        picture = None
        if photo is not None:
            picture = linear_to_srgb(sio.read_image(photo).clip(0.0, 1.0))
        sheet = preview.contact_sheet(material, photo=picture, size=size, flash=flash, natural=natural, seed=seed)
        preview.write_png(output, sheet)
    except SurfaceNetError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(1)
    click.echo(f"wrote {output} ({sheet.shape[1]}x{sheet.shape[0]})", err=True)
