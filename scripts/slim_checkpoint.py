"""Write a slim copy of a training checkpoint (no optimizer moments) for committing.

    .venv/bin/python scripts/slim_checkpoint.py runs/compact/last.pt models/checkpoints/surfacenet-compact.pt
    .venv/bin/python scripts/slim_checkpoint.py --drop-image-pooling runs/compact/last.pt runs/np/start.pt

``surfacenet train --resume SLIM.pt --out RUN_DIR`` continues from it (see
``checkpoint.slim_checkpoint``: same schedule, data stream and weights; Adam restarts its moments).
``--drop-image-pooling`` also removes the generator's ASPP image-pooling branch
(``checkpoint.without_image_pooling``), so that the resumed run trains without it.
"""

from __future__ import annotations

import sys

from surfacenet_cli.training.checkpoint import (
    load_checkpoint,
    save_checkpoint,
    slim_checkpoint,
    without_image_pooling,
)


def main(source: str, target: str, drop_image_pooling: bool = False) -> None:
    convert = without_image_pooling if drop_image_pooling else slim_checkpoint
    path = save_checkpoint(convert(load_checkpoint(source)), target)
    print(f"{path} ({path.stat().st_size / 2**20:.1f} MiB)")


if __name__ == "__main__":
    args = sys.argv[1:]
    drop = "--drop-image-pooling" in args
    args = [a for a in args if a != "--drop-image-pooling"]
    if len(args) != 2:
        sys.exit("usage: slim_checkpoint.py [--drop-image-pooling] SOURCE.pt TARGET.pt")
    main(args[0], args[1], drop)
