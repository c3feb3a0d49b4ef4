"""Average the generator weights of several checkpoints of one run (stochastic weight averaging).

    .venv/bin/python scripts/average_checkpoints.py OUT.pt runs/x/step_7000.pt runs/x/step_7100.pt ...

The result is a slim checkpoint (``checkpoint.averaged_checkpoint``): the last input's step,
config and discriminator with the mean generator weights; ``surfacenet export OUT.pt`` exports it
and ``surfacenet train --resume OUT.pt`` continues from it.
"""

from __future__ import annotations

import sys

from surfacenet_cli.training.checkpoint import averaged_checkpoint, load_checkpoint, save_checkpoint


def main(target: str, sources: list[str]) -> None:
    states = sorted((load_checkpoint(p) for p in sources), key=lambda s: int(s.get("step", 0)))
    out = averaged_checkpoint(states)
    path = save_checkpoint(out, target)
    print(f"{path}: mean of {len(states)} generators, steps {out['averaged_steps']} "
          f"({path.stat().st_size / 2**20:.1f} MiB)")


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit("usage: average_checkpoints.py OUT.pt IN.pt [IN.pt ...]")
    main(sys.argv[1], sys.argv[2:])
