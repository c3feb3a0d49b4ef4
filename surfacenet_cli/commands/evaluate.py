"""``surfacenet eval``: the paper's metrics of a model (or of predicted maps), beside the trivial baseline.

Exit codes: 0 done (and, with ``--bars``, every bar passed); 1 an error, or a bar failed;
2 usage error. Errors are one line on stderr; skipped materials are ``warning:`` lines.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from . import import_training

_LIGHTING_CHOICES = ("flash", "natural", "phone", "both", "all")
#: What --lighting both / all evaluate (one table each).
_LIGHTING_SETS = {"both": ("flash", "natural"), "all": ("flash", "natural", "phone")}


def _finite_or_none(value):
    """JSON has no NaN: undefined numbers (MS-SSIM of tiny images) become null."""
    if isinstance(value, float) and value != value:
        return None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite_or_none(v) for v in value]
    return value


def _write_json_atomically(path: Path, doc: dict) -> None:
    from ..io import atomic_write

    def write(temp: str) -> None:
        with open(temp, "w", encoding="utf-8") as f:
            json.dump(_finite_or_none(doc), f, indent=1, allow_nan=False)
            f.write("\n")

    atomic_write(path, write)


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--data", "data", required=True, type=click.Path(path_type=Path),
              help="Data: with --split, the root holding des19/ and pbr/; else a des19 root (gt/ + input/), "
                   "a folder of strips or material folders, or one of them.")
@click.option("--split", "split", type=click.Path(dir_okay=False, path_type=Path),
              help="Split file (JSON) listing the names of each subset, e.g. configs/split.json.")
@click.option("--subset", default="validation", show_default=True, help="Subset of the split file.")
@click.option("--inputs", "inputs", type=click.Path(file_okay=False, path_type=Path),
              help="Photos paired with --data's strips by name (des19 input/ layout: first square tile).")
@click.option("--model", "model", type=click.Path(path_type=Path),
              help="ONNX generator. Default: $SURFACENET_MODEL, else the shipped surfacenet-compact.onnx.")
@click.option("--predictions", "predictions", type=click.Path(file_okay=False, path_type=Path),
              help="Instead of running a model: a folder of predicted maps {name}_{map}.{ext} (capture's output).")
@click.option("--lighting", type=click.Choice(_LIGHTING_CHOICES), default="flash", show_default=True,
              help="Photos of rendered materials: flash, natural light, phone (the material laid out 4x4 "
                   "and shot whole by a phone: most tiles far from the flash), both (flash and natural) "
                   "or all three (one table each).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the rendered photos.")
@click.option("--size", type=click.IntRange(min=16), default=256, show_default=True,
              help="Side of rendered samples (materials are centre-cropped square and resampled).")
@click.option("--tile", type=click.IntRange(min=8), default=None, help="Tile side (default: the model's advice).")
@click.option("--overlap", type=click.IntRange(min=0), default=None, help="Tile overlap (default: the model's).")
@click.option("--flips", type=click.Choice(["1", "2", "4", "8"]), default="1", show_default=True,
              help="Average each tile over this many flipped/transposed copies (as capture --flips).")
@click.option("--threads", type=click.IntRange(min=0), default=0, show_default=True,
              help="onnxruntime threads (0: all cores).")
@click.option("--no-msssim", is_flag=True, help="Skip MS-SSIM (faster).")
@click.option("--bars", is_flag=True,
              help="Check the quality bars on the means (flash: every map RMSE <= 0.8x baseline, rendering "
                   "<= 0.6x, normal correlation >= 0.5; natural: every map <= 0.7x, rendering <= 0.5x); "
                   "exit 1 if one fails.")
@click.option("--save-inputs", "save_inputs", type=click.Path(file_okay=False, path_type=Path),
              help="Also write each sample's input photo as {name}.png here (in {lighting}/ with --lighting both or all), "
                   "to run capture on them and compare with --predictions. Without --model or --predictions, "
                   "only writes the photos.")
@click.option("--photo-sets", "photo_sets", is_flag=True,
              help="Also shoot each material as a photo set (5 flash photos given, 4 held back, rectified) and "
                   "report capture-set's fit, capture --refine, the network alone and the trivial maps: their maps "
                   "and their relighting of the held-back flashes (needs a model).")
@click.option("--json-out", "json_out", type=click.Path(dir_okay=False, path_type=Path),
              help="Write every number (per sample and means) to this JSON file.")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar.")
def evaluate(data, split, subset, inputs, model, predictions, lighting, seed, size, tile, overlap, flips, threads,
             no_msssim, bars, save_inputs, photo_sets, json_out, quiet) -> None:
    """RMSE per map and of 5 flash renderings, MS-SSIM per map, beside the trivial baseline
    (flat normal, photo as diffuse, roughness 0.5, specular 0.04).

    \b
    Examples:
      surfacenet eval --model models/surfacenet-compact.onnx --split configs/split.json --data ../shared/data
      surfacenet eval --model m.onnx --data ../shared/data/des19          # gt/ + authors' input/ renders
      surfacenet eval --model m.onnx --data my_materials/ --lighting natural
      surfacenet eval --data ../shared/data/des19 --save-inputs photos/   # photos only
      surfacenet capture photos/ -o maps/ --format png16
      surfacenet eval --predictions maps/ --data ../shared/data/des19     # compare capture's output
    """
    from tqdm import tqdm

    from ..errors import SurfaceNetError

    if model is not None and predictions is not None:
        raise click.UsageError("give --model or --predictions, not both")
    if inputs is not None and split is not None:
        raise click.UsageError("--inputs pairs photos with --data's strips; it does not combine with --split")
    warnings_seen: list[str] = []

    def warn(message: str) -> None:
        warnings_seen.append(message)
        tqdm.write(f"warning: {message}", file=sys.stderr)

    try:
        E = import_training("evaluation", "eval")

        if predictions is not None:
            source = {"predictions": str(predictions)}

            def predict(sample):
                # With --lighting both or all, {predictions}/{lighting}/ (as --save-inputs lays them out) wins.
                folder = predictions / sample.lighting
                folder = folder if folder.is_dir() else predictions
                return E.load_predictions(folder, sample.name, sample.photo.shape[:2])
        elif model is None and save_inputs is not None:
            source, predict = {}, None  # only write the photos
        else:
            from ..session import load_generator, resolve_model_path

            model_path, _ = resolve_model_path(model)
            generator = load_generator(model_path, threads=threads or None)
            source = {"model": str(model_path), "model_name": generator.name, "model_sha256": generator.sha256}

            def predict(sample):
                return E.predict_maps(generator, sample.photo, tile=tile, overlap=overlap, flips=int(flips))

        lightings = _LIGHTING_SETS.get(lighting, (lighting,))
        reports = []
        for light in lightings:
            samples = E.build_eval_set(data, split=split, subset=subset, lighting=light, seed=seed, size=size,
                                       inputs=inputs, on_skip=warn)
            if save_inputs is not None:
                from ..training.preview import write_png

                folder = save_inputs / light if len(lightings) > 1 else save_inputs
                folder.mkdir(parents=True, exist_ok=True)
                for sample in samples:
                    write_png(folder / f"{sample.name}.png", sample.photo)
                if predict is None:
                    click.echo(f"wrote {len(samples)} {light} photos to {folder}", err=True)
                    continue
            show = not quiet and sys.stderr.isatty()
            with tqdm(total=len(samples), desc=f"eval {light}", unit="material", disable=not show,
                      file=sys.stderr) as bar:
                report = E.evaluate(samples, predict, with_msssim=not no_msssim,
                                    on_sample=lambda done, total: bar.update(done - bar.n))
            for message in report.skipped:
                warn(message)
            reports.append(report)

        if predict is None:
            return
        set_report = None
        if photo_sets:
            if model is None and predictions is not None:
                raise click.UsageError("--photo-sets runs the network on its own photos: give --model, not --predictions")
            set_report = _photo_sets(E, generator, data, split, subset, seed, size, tile, overlap, quiet, warn)
        results = []
        for i, report in enumerate(reports):
            if i:
                click.echo("")
            click.echo(E.format_table(report))
        if set_report is not None:
            from ..fitting.evaluation import format_photo_set_table

            click.echo("")
            click.echo(format_photo_set_table(set_report))
        if bars:
            click.echo("")
            for report in reports:
                for result in E.check_bars(report):
                    results.append(result)
                    click.echo(result.line())
        if json_out is not None:
            doc = {
                **source,
                "data": str(data),
                "split": None if split is None else str(split),
                "subset": subset if split is not None else None,
                "seed": seed,
                "size": size,
                "rendering_rmse": "5 flash renderings (centre + 4 quadrants), clipped to [0, 1], sRGB-encoded",
                "map_rmse": "stored [0, 1] encoding: normal (n + 1) / 2, other maps linear",
                "results": [r.to_json() for r in reports],
                "bars": [
                    {"lighting": r.lighting, "group": r.group, "metric": r.metric, "kind": r.kind,
                     "value": r.value, "limit": r.limit, "passed": r.passed}
                    for r in results
                ],
                "warnings": warnings_seen,
            }
            if set_report is not None:
                doc["photo_sets"] = set_report.to_json()
            _write_json_atomically(json_out, doc)
    except SurfaceNetError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(1)
    if bars and not all(r.passed for r in results):
        sys.exit(1)


def _photo_sets(E, generator, data, split, subset, seed, size, tile, overlap, quiet, warn):
    """The photo-set part (:mod:`surfacenet_cli.fitting.evaluation`) on the split's materials."""
    import numpy as np
    from tqdm import tqdm

    from ..fitting.evaluation import evaluate_photo_sets

    samples = E.build_eval_set(data, split=split, subset=subset, lighting="flash", seed=seed, size=size, on_skip=warn)
    materials = [(s.name, s.group, E.maps_tensor(E.resize_maps(s.maps, (size, size)))) for s in samples]

    def network(photo: np.ndarray):
        return E.maps_tensor(E.predict_maps(generator, photo, tile=tile, overlap=overlap))

    show = not quiet and sys.stderr.isatty()
    with tqdm(total=len(materials), desc="photo sets", unit="material", disable=not show, file=sys.stderr) as bar:
        return evaluate_photo_sets(materials, network, seed=seed, on_item=lambda done, total: bar.update(done - bar.n))
