"""Convert a training checkpoint's generator to ASPP without image pooling (tile-consistent).

    .venv/bin/python scripts/drop_image_pooling.py runs/compact/last.pt runs/compact-np/start.pt
    surfacenet train --resume runs/compact-np/start.pt --out runs/compact-np --steps N

See ``checkpoint.without_image_pooling``: the pooling branch and the projection columns that read
it are removed, everything else (discriminator, step, schedule, RNG) continues; Adam restarts.
"""

from __future__ import annotations

import sys

from surfacenet_cli.training.checkpoint import load_checkpoint, save_checkpoint, without_image_pooling


def main(source: str, target: str) -> None:
    path = save_checkpoint(without_image_pooling(load_checkpoint(source)), target)
    print(f"{path} ({path.stat().st_size / 2**20:.1f} MiB)")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: drop_image_pooling.py SOURCE.pt TARGET.pt")
    main(sys.argv[1], sys.argv[2])
