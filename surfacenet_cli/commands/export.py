"""``surfacenet export``: a training checkpoint in, a verified ONNX generator (fp32 or int8) out."""

from __future__ import annotations

import sys
from pathlib import Path

import click

__all__ = ["export"]


@click.command("export", context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("checkpoint", type=click.Path(path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path), help="ONNX file to write.")
@click.option("--quantize", type=click.Choice(["int8"]), default=None,
              help="Write an int8 (static QDQ) model instead of float32.")
@click.option("--name", default=None, help="Model name in the metadata [default: surfacenet-<config>].")
@click.option("--model-version", default=None, help="Model version in the metadata [default: <package>+step<N>].")
@click.option("--opset", type=click.IntRange(min=17), default=17, show_default=True, help="ONNX opset.")
@click.option("--exporter", type=click.Choice(["legacy", "dynamo"]), default="legacy", show_default=True,
              help="torch.onnx exporter (dynamo needs --opset 18 or more).")
@click.option("--tile-size", type=click.IntRange(min=8), default=None,
              help="Tile size advised to capture (multiple of 8) [default: the largest crop side the "
                   "checkpoint has trained at].")
@click.option("--tile-overlap", type=click.IntRange(min=0), default=None,
              help="Tile overlap advised to capture [default: 64, or a quarter of a tile of 128 or less].")
@click.option("--tile-level", is_flag=True,
              help="Advise capture to level the tiles against each other (capture --level-tiles), for a model "
                   "whose tiles sit at their own levels: scripts/tile_grid.py measures whether they do.")
@click.option("--calibration", type=click.Choice(["procedural", "random"]), default="procedural", show_default=True,
              help="int8 calibration inputs: rendered procedural materials, or noise.")
@click.option("--calibration-count", type=click.IntRange(min=1), default=8, show_default=True)
@click.option("--threads", type=click.IntRange(min=0), default=0, help="CPU threads (0: all).")
@click.option("-q", "--quiet", is_flag=True, help="No progress messages.")
def export(checkpoint: Path, output: Path, quantize: str | None, name: str | None, model_version: str | None,
           opset: int, exporter: str, tile_size: int | None, tile_overlap: int | None, tile_level: bool,
           calibration: str, calibration_count: int, threads: int, quiet: bool) -> None:
    """Export CHECKPOINT's generator to an ONNX file that `surfacenet capture` runs.

    The graph takes any batch and any height and width that are multiples of 8. Before anything
    is written it is run through onnxruntime at two sizes (256x256 batch 2, 192x320), and its
    error against a float64 PyTorch reference must stay within 4x PyTorch's own float32 error in
    RMS and 16x at the worst value (plus about one float32 step): rounding noise passes on any CPU,
    a wrong graph does not. Run `surfacenet eval --model OUTPUT ...` to measure the accuracy of an
    int8 file against the float one.
    """
    from ..errors import SurfaceNetError

    if exporter == "dynamo" and opset < 18:
        raise click.BadParameter("the dynamo exporter writes opset 18 or later", param_hint="--opset")
    if tile_size is not None and tile_size % 8:
        raise click.BadParameter(f"{tile_size} is not a multiple of 8", param_hint="--tile-size")
    if tile_size is not None and tile_overlap is not None and tile_overlap * 2 >= tile_size:
        raise click.BadParameter("must be less than half the tile size", param_hint="--tile-overlap")

    import torch

    from ..training.export import export_onnx

    if threads:
        torch.set_num_threads(threads)
    show = sys.stderr.isatty() and not quiet

    def progress(stage: str) -> None:
        if show:
            click.echo(f"export: {stage}...", err=True)

    try:
        report = export_onnx(checkpoint, output, name=name, version=model_version, opset=opset, exporter=exporter,
                             quantize=quantize, calibration=calibration, calibration_count=calibration_count,
                             tile_size=tile_size, tile_overlap=tile_overlap, tile_level=tile_level,
                             threads=threads or None,
                             progress=progress)
    except SurfaceNetError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(1)
    parity = ", ".join(f"{k} rms {v['onnx_rms']:.1e}/{v['pytorch_rms']:.1e} max {v['onnx_max']:.1e}/{v['pytorch_max']:.1e}"
                       for k, v in report.parity.items())
    line = (f"{report.path}: {report.contract.name} {report.contract.version}, {report.parameters / 1e6:.2f} M params, "
            f"{report.gflops:.1f} GFLOPs/256², opset {report.opset}, {report.size_bytes / 2**20:.1f} MiB, "
            f"tiles {report.contract.tile_size}/{report.contract.tile_overlap}"
            f"{' levelled' if report.contract.tile_level else ''}; "
            f"fp32 parity, error vs float64 (onnx/PyTorch fp32): {parity}")
    if report.quantized:
        q = ", ".join(f"{k} {v['max_abs_diff']:.1e}" for k, v in report.quantized.items())
        line += f"; int8 vs fp32 PyTorch max|diff| {q}"
    click.echo(line)
