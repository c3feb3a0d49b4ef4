"""Write a slim copy of a training checkpoint (no optimizer moments) for committing.

    .venv/bin/python scripts/slim_checkpoint.py runs/compact/last.pt models/checkpoints/surfacenet-compact.pt

``surfacenet train --resume SLIM.pt --out RUN_DIR`` continues from it (see
``checkpoint.slim_checkpoint``: same schedule, data stream and weights; Adam restarts its moments).
"""

from __future__ import annotations

import sys

from surfacenet_cli.training.checkpoint import load_checkpoint, save_checkpoint, slim_checkpoint


def main(source: str, target: str) -> None:
    path = save_checkpoint(slim_checkpoint(load_checkpoint(source)), target)
    print(f"{path} ({path.stat().st_size / 2**20:.1f} MiB)")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: slim_checkpoint.py SOURCE.pt TARGET.pt")
    main(sys.argv[1], sys.argv[2])
