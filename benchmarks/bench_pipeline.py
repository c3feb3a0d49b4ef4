"""Throughput of the real training loop (``Trainer.run``) per recipe, side by side with an older version.

Each recipe runs in a subprocess of its own: a preset (``--preset``, repeatable) of this checkout,
and ``--baseline REV:PRESET`` — the same loop of an older commit (extracted with ``git archive``),
so ratios such as "4x the samples per hour of 0.2.1" are measured in one invocation, on one machine
state, instead of remembered. Everything the loop does is timed: the data stream (in loader
workers when the preset has them), rendering, the generator, every loss, the discriminator and the
real-photo stream, at their configured cadence.

The steady state is measured, not the warm start: the adversarial term is on from step 0, and the
loop is sampled at the middle of each phase of the preset's crop-size curriculum, each weighted by
its share of the run's steps (``--phases curriculum``, the default; a preset without a curriculum
is sampled at mid-run), so the rates are those of the whole run; ``--phases 0.2,0.5`` samples
given fractions with equal weights. Validation and checkpoints are off. Per sample point: ``--warmup``
untimed steps (oneDNN kernel choice for the crop size, loader start-up), then ``--steps`` timed.

Printed (Markdown): per recipe the mean crop side, seconds per step, samples per second and per
hour, crop megapixels per second and the ratios to the baseline; then, for recipes whose code
reports them, the share of each part of the step, and the data stream's own cost measured
in-process (hidden behind the step when loader workers prepare it).

    python benchmarks/bench_pipeline.py --preset compact-cpu --baseline 4791bc1:compact-cpu

Rounds: ``--rounds N`` runs the recipes N times in alternation (baseline, recipes, baseline, ...).
On a shared machine whose speed drifts over minutes (a 2-core cloud VM measured 5.4x one hour and
3.6x two hours later), each round's ratio compares neighbouring runs; the table pools the rounds,
and the ratio of each round is printed below it, so the spread is measured too.

Precision: every recipe runs at the one this machine computes fastest. A baseline whose preset
asks for bf16 runs in fp32 on a CPU without native bf16 (no AMX or AVX-512 BF16), where oneDNN
emulates it at many times the cost (15x a generator step on a 2-core AVX2 EPYC): a ratio against
that would measure the emulation, not the loop. The table says which precision each recipe ran at.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: The last commit of 0.2.1's training code (the recipe the throughput issue measures against).
BASELINE_0_2_1 = "4791bc1"


# ------------------------------------------------------------------------------ worker side


def _worker(args: argparse.Namespace) -> int:
    """Runs inside the subprocess, importing ``surfacenet_cli`` from ``PYTHONPATH``."""
    # As `surfacenet train` runs (set before torch loads), for every version measured.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from surfacenet_cli.training.config import load_config
    from surfacenet_cli.training.trainer import Trainer
    overrides = ["validation.every=0", "checkpoint.every=0", "log_every=1", "loss.adversarial_start=0",
                 *args.set]
    config = load_config(preset_name=args.preset, overrides=overrides)
    total = int(config["steps"])
    out: dict = {"preset": args.preset, "phases": []}
    points = _sample_points(config, args.phases)
    with tempfile.TemporaryDirectory(prefix="bench-pipeline-") as tmp:
        trainer = Trainer(config, tmp)
        out["precision"] = str(trainer.precision)  # "auto" resolved, in code that knows it
        import inspect

        # Versions whose loop reports per-part timings (Trainer.run(profile=True)) are profiled.
        profile = {"profile": True} if "profile" in inspect.signature(trainer.run).parameters else {}
        for fraction, weight in points:
            start = min(total - args.warmup - args.steps, int(fraction * total))
            trainer.step = start
            reports: list = []
            trainer.run(stop_at=start + args.warmup + args.steps, on_step=reports.append, **profile)
            records = [json.loads(line) for line in (Path(tmp) / "metrics.jsonl").read_text().splitlines()]
            timed = [r for r in records if r["step"] > start + args.warmup]
            timed_reports = [r for r in reports if r.step > start + args.warmup]
            phase = {
                "fraction": fraction,
                "weight": weight,
                "seconds": [r["seconds"] for r in timed],
                "data_seconds": [r["data_seconds"] for r in timed],
                "crop": [int(r.get("crop", config["crop_size"])) for r in timed],
                "batch": [int(r.get("batch", config["batch_size"])) for r in timed],
                "timings": [dict(getattr(r, "timings", None) or {}) for r in timed_reports],
            }
            out["phases"].append(phase)
        out["data_cost"] = _data_cost(trainer, config, points, args)
        trainer.close()
    print("BENCH-JSON " + json.dumps(out))
    return 0


def _sample_points(config: dict, phases: list[float] | str) -> list[tuple[float, float]]:
    """``(fraction of the run, weight)`` points to time: the curriculum's phase midpoints weighted
    by the phases' lengths, or the given fractions with equal weights."""
    if phases != "curriculum":
        return [(float(f), 1.0) for f in phases]
    schedule = config.get("crop_schedule") or []
    if not schedule:
        return [(0.5, 1.0)]
    points, start = [], 0.0
    for phase in schedule:
        until = float(phase.get("until", 1.0))
        points.append(((start + until) / 2, until - start))
        start = until
    return points


def _data_cost(trainer, config: dict, points: list, args: argparse.Namespace) -> dict:
    """Seconds per batch of the data stream's parts, in this process (what loader workers hide)."""
    import torch

    data = trainer.data
    batch, real = int(config["batch_size"]), int(config["real_batch_size"]) or int(config["batch_size"])
    start = int(points[0][0] * int(config["steps"]))
    maps_s, render_s = [], []
    with torch.no_grad():
        data.materials(start, batch, real)  # brings the procedural pool to this step (untimed)
        for step in range(start + 1, start + 7):
            t0 = time.perf_counter()
            part = data.materials(step, batch, real)
            t1 = time.perf_counter()
            data.render(part)
            t2 = time.perf_counter()
            maps_s.append(t1 - t0)
            render_s.append(t2 - t1)
    return {"materials": statistics.mean(maps_s), "render": statistics.mean(render_s)}


# ------------------------------------------------------------------------------ driver side


def _extract(rev: str, dest: Path) -> Path:
    """The tree of commit ``rev`` under ``dest`` (``git archive``)."""
    archive = dest / "tree.tar"
    subprocess.run(["git", "-C", str(REPO), "archive", "--format=tar", "-o", str(archive), rev], check=True)
    with tarfile.open(archive) as tar:
        tar.extractall(dest / "tree", filter="data")
    archive.unlink()
    return dest / "tree"


def _run(label: str, code_root: Path, preset: str, args: argparse.Namespace,
         extra: list[str] | None = None) -> dict:
    env = {**os.environ, "PYTHONPATH": str(code_root)}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--preset", preset,
           "--steps", str(args.steps), "--warmup", str(args.warmup),
           "--phases", args.phases if args.phases == "curriculum" else ",".join(str(f) for f in args.phases)]
    for item in [*args.set, *(extra or [])]:
        cmd += ["--set", item]
    print(f"  running {label} ...", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout[-3000:] + proc.stderr[-3000:])
        raise SystemExit(f"{label}: the benchmark worker failed (exit {proc.returncode})")
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("BENCH-JSON "))
    result = json.loads(line.removeprefix("BENCH-JSON "))
    result["label"] = label
    print(f"  {label}: done in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    return result


def _fastest_precision(args: argparse.Namespace) -> list[str]:
    """Overrides that run an older recipe at this machine's fastest precision: fp32 where bf16 is
    not native (older code knows no ``auto``); nothing where it is (its own preset's choice), or
    where ``--set precision=...`` chose for every recipe."""
    if any(item.startswith("precision=") for item in args.set):
        return []
    import torch

    from surfacenet_cli.training.step import native_bf16

    return [] if native_bf16(torch.device("cpu")) else ["precision=fp32"]


def summarise(result: dict) -> dict:
    """Weighted totals over the sample points: per step, the points' mean seconds, samples and
    crop pixels are weighted by the points' weights (their shares of the run)."""
    seconds = samples = pixels = weights = 0.0
    parts: dict[str, float] = {}
    steps = 0
    data_wait = 0.0
    for phase in result["phases"]:
        n = len(phase["seconds"])
        w = float(phase.get("weight", 1.0)) / n
        weights += float(phase.get("weight", 1.0))
        steps += n
        for s, c, b, d in zip(phase["seconds"], phase["crop"], phase["batch"], phase["data_seconds"], strict=True):
            seconds += w * s
            samples += w * b
            pixels += w * b * c * c
            data_wait += w * d
        for timing in phase["timings"]:
            for key, value in timing.items():
                if key != "data":  # the same reading as data_seconds, listed as waiting for data
                    parts[key] = parts.get(key, 0.0) + w * value
    return {"seconds": seconds, "samples": samples, "pixels": pixels, "steps": steps, "weights": weights,
            "precision": result.get("precision", "?"),
            "crop": (pixels / samples) ** 0.5, "parts": parts, "data_wait": data_wait,
            "data_cost": result.get("data_cost", {})}


def merge_rounds(rounds: list[dict]) -> dict:
    """One recipe's results of several rounds as one: their sample points pooled (each keeps its
    weight, so every round counts alike), the first round's in-process data cost."""
    merged = dict(rounds[0])
    merged["phases"] = [phase for result in rounds for phase in result["phases"]]
    return merged


def round_ratios(rounds: dict[str, list[dict]], baseline_label: str) -> dict[str, list[tuple[float, float]]]:
    """Per recipe, per round: ``(samples/h, crop Mpx/s)`` over the baseline's in the same round."""
    out: dict[str, list[tuple[float, float]]] = {}
    base = [summarise(r) for r in rounds[baseline_label]]
    for label, results in rounds.items():
        if label == baseline_label:
            continue
        out[label] = []
        for b, result in zip(base, results, strict=True):
            row = summarise(result)
            out[label].append((row["samples"] / row["seconds"] / (b["samples"] / b["seconds"]),
                               row["pixels"] / row["seconds"] / (b["pixels"] / b["seconds"])))
    return out


def report(results: list[dict], baseline_label: str | None) -> str:
    rows = {r["label"]: summarise(r) for r in results}
    base = rows.get(baseline_label) if baseline_label else None
    lines = ["| recipe | precision | steps timed | mean crop (px) | s/step | samples/s | samples/h | crop Mpx/s |"
             + (" samples/h ratio | Mpx/s ratio |" if base else ""),
             "|---|---|---|---|---|---|---|---|" + ("---|---|" if base else "")]
    for label, row in rows.items():
        rate = row["samples"] / row["seconds"]
        mpx = row["pixels"] / row["seconds"] / 1e6
        line = (f"| {label} | {row['precision']} | {row['steps']} | {row['crop']:.0f} | "
                f"{row['seconds'] / row['weights']:.3f} | "
                f"{rate:.2f} | {rate * 3600:,.0f} | {mpx:.3f} |")
        if base:
            base_rate = base["samples"] / base["seconds"]
            base_mpx = base["pixels"] / base["seconds"] / 1e6
            line += f" {rate / base_rate:.2f}x | {mpx / base_mpx:.2f}x |"
        lines.append(line)
    for label, row in rows.items():
        lines += ["", f"Where the time goes, {label} (share of the timed steps' wall time):", "",
                  "| part | share |", "|---|---|"]
        lines.append(f"| waiting for data | {row['data_wait'] / row['seconds']:.1%} |")
        accounted = row["data_wait"]
        for key, value in sorted(row["parts"].items(), key=lambda kv: -kv[1]):
            lines.append(f"| {key} | {value / row['seconds']:.1%} |")
            accounted += value
        lines.append(f"| other (loop, logging, unlisted parts) | {max(0.0, 1 - accounted / row['seconds']):.1%} |")
        cost = row["data_cost"]
        if cost:
            lines.append(f"\nData stream cost per batch, in-process: materials {cost['materials'] * 1e3:.0f} ms, "
                         f"rendering {cost['render'] * 1e3:.0f} ms.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", action="append", default=None, help="preset of this checkout (repeatable)")
    parser.add_argument("--baseline", default=f"{BASELINE_0_2_1}:compact-cpu",
                        help="REV:PRESET of an older commit to run beside them ('' = none)")
    parser.add_argument("--steps", type=int, default=12, help="timed steps per sample point")
    parser.add_argument("--warmup", type=int, default=4, help="untimed steps per sample point")
    parser.add_argument("--phases", default="curriculum",
                        help="'curriculum' (each crop-curriculum phase's middle, weighted by its length) "
                             "or comma-separated run fractions (equal weights)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="config override for every recipe (e.g. data.num_workers=0)")
    parser.add_argument("--variant", action="append", default=[], metavar="NAME:KEY=VALUE[;KEY=VALUE]",
                        help="the first preset with these overrides, as one more recipe (repeatable)")
    parser.add_argument("--rounds", type=int, default=1,
                        help="run the recipes this many times in alternation and pool them (see Rounds above)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.phases != "curriculum":
        args.phases = [float(f) for f in str(args.phases).split(",") if f]
    if args.worker:
        args.preset = args.preset[0]
        return _worker(args)
    if args.rounds < 1:
        parser.error("--rounds must be at least 1")
    presets = args.preset or ["compact-cpu"]
    baseline_label = None
    with tempfile.TemporaryDirectory(prefix="bench-pipeline-code-") as tmp:
        recipes: list[tuple[str, Path, str, list[str]]] = []
        if args.baseline:
            rev, _, preset = args.baseline.partition(":")
            root = _extract(rev, Path(tmp))
            baseline_label = f"{preset} @ {rev}"
            recipes.append((baseline_label, root, preset or "compact-cpu", _fastest_precision(args)))
        for preset in presets:
            recipes.append((f"{preset} @ this checkout", REPO, preset, []))
        for variant in args.variant:
            name, _, sets = variant.partition(":")
            recipes.append((f"{presets[0]} + {name}", REPO, presets[0], [item for item in sets.split(";") if item]))
        rounds: dict[str, list[dict]] = {label: [] for label, *_ in recipes}
        for number in range(args.rounds):
            if args.rounds > 1:
                print(f"round {number + 1} of {args.rounds}", file=sys.stderr, flush=True)
            for label, root, preset, extra in recipes:
                rounds[label].append(_run(label, root, preset, args, extra))
    results = [merge_rounds(rs) for rs in rounds.values()]
    where = ("the middle of each crop-curriculum phase, weighted by its length" if args.phases == "curriculum"
             else f"run fractions {', '.join(f'{f:g}' for f in args.phases)}")
    print(f"\nTraining loop throughput: {args.steps} timed steps after {args.warmup} warm-up at {where}; "
          "adversarial term on; validation and checkpoints off.\n")
    print(report(results, baseline_label))
    if baseline_label and args.rounds > 1:
        print(f"\nRatios to {baseline_label} per round (samples/h, crop Mpx/s):\n")
        for label, ratios in round_ratios(rounds, baseline_label).items():
            listed = ", ".join(f"{a:.2f}x / {b:.2f}x" for a, b in ratios)
            print(f"- {label}: {listed}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
