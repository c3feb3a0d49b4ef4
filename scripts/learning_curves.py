"""Learning curves of training runs: validation metrics against samples seen, as a PNG and a table.

Reads each run's ``metrics.jsonl`` (the validation records ``surfacenet train`` writes every
``validation.every`` steps) and plots, against synthetic samples seen in that run (step × batch
size), the flash and natural-light validation normal correlation and rendering RMSE. Used to pick
a training recipe by curves at equal budget (docs/training-log.md).

    python scripts/learning_curves.py runs/curves/a runs/curves/b --labels A,B -o docs/images/curves.png
    python scripts/learning_curves.py runs/curves/a --group pbr    # one validation group's metrics
    python scripts/learning_curves.py runs/curves/a runs/curves/b --offsets 0,118020  # b branched from a
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

PANELS = (("flash", "normal_corr", "normal correlation (flash)"),
          ("flash", "rendering", "rendering RMSE (flash)"),
          ("natural", "normal_corr", "normal correlation (natural)"),
          ("natural", "rendering", "rendering RMSE (natural)"))


def read_curve(run: Path, group: str = "all") -> list[dict]:
    """``[{"samples", "step", "seconds", "tile", "flash": {...}, "natural": {...}}, ...]`` of one run.

    ``tile``: how validation ran the generator, ``"whole"`` images or ``"SIDE/OVERLAP"`` tiles
    (``validation.tile``); the plot draws each as a line of its own, as they measure different things.

    ``group``: whose metrics each lighting's dict holds: ``all`` items or one validation group
    (``des19``, ``pbr``); a lighting without that group is left out of the point.

    Samples are counted from the step the run started at (0 for a run from scratch or from
    ``--init-from``; the resumed step for a run continued in a new folder): the first log line's
    step minus ``log_every``. ``seconds`` sums the logged step times (one line per ``log_every``
    steps, so it is a sample of them unless ``log_every`` is 1).
    """
    config = json.loads((run / "config.json").read_text())
    batch = int(config["batch_size"])
    log_every = int(config.get("log_every", 1))
    points = []
    start = None
    seconds = 0.0
    for line in (run / "metrics.jsonl").read_text().splitlines():
        record = json.loads(line)
        # The first line is written after the run's first log_every steps.
        start = record["step"] - log_every if start is None else start
        seconds += float(record.get("seconds", 0.0))
        validation = record.get("validation")
        if validation:
            points.append({"samples": (record["step"] - start) * batch, "step": record["step"],
                           "seconds": seconds, "tile": "/".join(map(str, validation.get("tile") or [])) or "whole",
                           **{light: validation[light][group] for light in ("flash", "natural")
                              if group in validation.get(light, {})}})
    return points


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="run folders (with metrics.jsonl and config.json)")
    parser.add_argument("--labels", default=None, help="comma-separated names, one per run")
    parser.add_argument("-o", "--out", type=Path, default=None, help="PNG to write")
    parser.add_argument("--group", default="all", help="validation group to report: all (default), des19, pbr")
    parser.add_argument("--offsets", default=None,
                        help="comma-separated samples to add to each run's axis (a run branched from "
                             "another with --init-from: the parent's samples at the branch point)")
    args = parser.parse_args(argv)
    labels = args.labels.split(",") if args.labels else [run.name for run in args.runs]
    if len(labels) != len(args.runs):
        parser.error("--labels needs one name per run")
    try:
        offsets = [int(v) for v in args.offsets.split(",")] if args.offsets else [0] * len(args.runs)
    except ValueError:
        parser.error(f"--offsets needs integers, got {args.offsets!r}")
    if len(offsets) != len(args.runs):
        parser.error("--offsets needs one number per run")
    curves = {}
    for label, run, offset in zip(labels, args.runs, offsets, strict=True):
        try:
            curves[label] = [{**p, "samples": p["samples"] + offset} for p in read_curve(run, args.group)]
        except (OSError, json.JSONDecodeError, KeyError) as exc:
            print(f"error: {run}: cannot read its metrics ({exc})", file=sys.stderr)
            return 1
    print("| run | samples | step | flash normal corr | flash rendering | natural normal corr | natural rendering "
          "| tile |")
    print("|---|---|---|---|---|---|---|---|")
    for label, points in curves.items():
        for p in points:
            cells = [f"{p.get(light, {}).get(key, float('nan')):.4f}" for light, key, _ in PANELS]
            print(f"| {label} | {p['samples']:,} | {p['step']} | {cells[0]} | {cells[1]} | {cells[2]} | {cells[3]} "
                  f"| {p['tile']} |")
    if args.out is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(2, 2, figsize=(10, 7), constrained_layout=True)
        for ax, (light, key, title) in zip(axes.flat, PANELS, strict=True):
            for i, (label, points) in enumerate(curves.items()):
                tiles = list(dict.fromkeys(p["tile"] for p in points))
                for tile in tiles:
                    xs = [p["samples"] for p in points if light in p and p["tile"] == tile]
                    ys = [p[light][key] for p in points if light in p and p["tile"] == tile]
                    name = label if tile == "whole" else f"{label} ({tile} tiles)"
                    ax.plot(xs, ys, marker="o" if tile == "whole" else "s", markersize=3,
                            linestyle="-" if tile == "whole" else "--", color=f"C{i}", label=name)
            ax.set_title(title if args.group == "all" else f"{title}, {args.group}")
            ax.set_xlabel("samples seen in the run" + (" (branches from their parent's point)" if any(offsets) else ""))
            ax.grid(alpha=0.3)
        axes.flat[0].legend()
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_name(f".{args.out.name}.tmp.png")
        fig.savefig(tmp, dpi=90)
        tmp.replace(args.out)
        print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
