"""``surfacenet marker-sheet``: print the marker sheet capture-set's photos are taken on (needs OpenCV)."""

from __future__ import annotations

import sys
from pathlib import Path

import click


@click.command("marker-sheet", context_settings={"help_option_names": ["-h", "--help"]})
@click.option("-o", "--output", "output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The page to write: .pdf or .png. sheet.json (its geometry) goes beside it.")
@click.option("--page", type=click.Choice(["A4", "Letter"]), default="A4", show_default=True, help="Paper size.")
@click.option("--dpi", type=click.IntRange(min=72, max=1200), default=300, show_default=True,
              help="Resolution of the page image (the PDF embeds it at this resolution).")
@click.option("--dictionary", default=None, metavar="DICT_...",
              help="cv2.aruco dictionary of the markers (default DICT_4X4_50; e.g. DICT_APRILTAG_36h11).")
def marker_sheet(output: Path, page: str, dpi: int, dictionary: str | None) -> None:
    """Write a printable marker sheet and its geometry (sheet.json).

    Print it at 100 % (the scale bar must measure 100 mm), cut out the square window, lay the sheet
    flat on the material and take flash photos with 'surfacenet capture-set' in mind
    (docs/capture-set.md).
    """
    from ..errors import SurfaceNetError
    from ..markers import DEFAULT_DICTIONARY, default_sheet, require_cv2, write_sheet

    try:
        cv2 = require_cv2()
        name = dictionary or DEFAULT_DICTIONARY
        if not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
            raise click.BadParameter(f"unknown dictionary {name!r}; e.g. DICT_4X4_50, DICT_5X5_100, DICT_APRILTAG_36h11",
                                     param_hint="--dictionary")
        sheet = default_sheet(page, name)
        json_path = write_sheet(sheet, output, dpi=dpi)
    except SurfaceNetError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(1)
    click.echo(f"surfacenet marker-sheet: wrote {output} ({page}, {dpi} dpi) and {json_path}", err=True)
