"""Write a slim copy of a training checkpoint (no optimizer moments) for committing.

    .venv/bin/python scripts/slim_checkpoint.py runs/compact/last.pt models/checkpoints/surfacenet-compact.pt
    .venv/bin/python scripts/slim_checkpoint.py --drop-image-pooling runs/compact/last.pt runs/np/start.pt

``surfacenet train --resume SLIM.pt --out RUN_DIR`` continues from it (see
``checkpoint.slim_checkpoint``: same schedule, data stream and weights; Adam restarts its moments).
``--drop-image-pooling`` also removes the generator's ASPP image-pooling branch
(``checkpoint.without_image_pooling``), so that the resumed run trains without it.
``--zero-unreached-taps`` zeroes the outer taps of the ASPP branches whose rate the training crop
cannot reach (``checkpoint.with_unreached_taps_zeroed``): the same network at the crop size, and
no untrained noise on larger capture tiles.
"""

from __future__ import annotations

import sys

from surfacenet_cli.training.checkpoint import (
    load_checkpoint,
    save_checkpoint,
    slim_checkpoint,
    with_unreached_taps_zeroed,
    without_image_pooling,
)


def main(source: str, target: str, drop_image_pooling: bool = False, zero_taps: bool = False) -> None:
    state = without_image_pooling(load_checkpoint(source)) if drop_image_pooling else load_checkpoint(source)
    if zero_taps:
        state, rates = with_unreached_taps_zeroed(state)
        print(f"zeroed the outer taps of the rate {rates} branches" if rates else "no unreached taps")
    path = save_checkpoint(slim_checkpoint(state), target)
    print(f"{path} ({path.stat().st_size / 2**20:.1f} MiB)")


if __name__ == "__main__":
    flags = {"--drop-image-pooling", "--zero-unreached-taps"}
    args = sys.argv[1:]
    paths = [a for a in args if a not in flags]
    if len(paths) != 2 or any(a.startswith("-") for a in paths):
        sys.exit("usage: slim_checkpoint.py [--drop-image-pooling] [--zero-unreached-taps] SOURCE.pt TARGET.pt")
    main(paths[0], paths[1], "--drop-image-pooling" in args, "--zero-unreached-taps" in args)
