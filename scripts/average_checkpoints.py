"""Average the generator weights of several checkpoints of one run (stochastic weight averaging).

    .venv/bin/python scripts/average_checkpoints.py OUT.pt runs/x/step_7000.pt runs/x/step_7100.pt ...
    .venv/bin/python scripts/average_checkpoints.py --statistics 128 OUT.pt runs/x/weights/step_*.pt

The result is a slim checkpoint (``checkpoint.averaged_checkpoint``): the last input's step,
config and discriminator with the mean generator weights; ``surfacenet export OUT.pt`` exports it
and ``surfacenet train --resume OUT.pt`` continues from it. Its BatchNorm statistics are the mean
of the inputs' own; ``--statistics N`` re-estimates them for the mean weights on the generator
inputs of the run's last N steps (``trainer.with_refreshed_statistics``; the data must be where
the run's config says).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from surfacenet_cli.errors import SurfaceNetError
from surfacenet_cli.training.checkpoint import averaged_checkpoint, load_checkpoint, save_checkpoint


def main(target: str, sources: list[str], statistics: int = 0) -> None:
    states = sorted((load_checkpoint(p) for p in sources), key=lambda s: int(s.get("step", 0)))
    out = averaged_checkpoint(states)
    if statistics:
        from surfacenet_cli.training.trainer import with_refreshed_statistics

        with tempfile.TemporaryDirectory() as tmp:
            mean = save_checkpoint(out, Path(tmp) / "mean.pt")
            out = with_refreshed_statistics(mean, batches=statistics)
    path = save_checkpoint(out, target)
    refreshed = f", statistics of steps {out['statistics_steps']}" if statistics else ""
    print(f"{path}: mean of {len(states)} generators, steps {out['averaged_steps']}{refreshed} "
          f"({path.stat().st_size / 2**20:.1f} MiB)")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--statistics", type=int, default=0, metavar="N",
                        help="re-estimate BatchNorm statistics on the run's last N steps' inputs")
    parser.add_argument("target")
    parser.add_argument("sources", nargs="+")
    args = parser.parse_args()
    try:
        main(args.target, args.sources, args.statistics)
    except (SurfaceNetError, ValueError) as exc:
        sys.exit(f"average_checkpoints: {exc}")
