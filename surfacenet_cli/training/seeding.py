"""Seeds for every random draw of training, as pure functions of ``(seed, step, rank, stream)``.

Every random draw of step ``s`` on rank ``k`` comes from generators seeded by
``derive_seed(seed, s, k, stream)``: which source and material each sample comes from, its crop
and augmentation, its scene and camera, the real photos, the rendering loss's scenes, and torch's
global RNG (dropout). The procedural material pool is a pure function of ``(seed, k, s)`` too. So
the data stream needs no iterator state: a run resumed from a checkpoint at step ``s`` sees exactly
the batches an uninterrupted run sees, and ends with the same weights (on CPU, with deterministic
algorithms).
"""

from __future__ import annotations

import hashlib
from typing import Any

import torch

__all__ = ["derive_seed", "step_generator", "randint_below", "BIG_INDEX"]


def derive_seed(*parts: Any) -> int:
    """A 63-bit seed from any hashable parts (stable across processes and Python versions)."""
    digest = hashlib.blake2b(repr(parts).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & ((1 << 63) - 1)


def step_generator(seed: int, step: int, rank: int, stream: str) -> torch.Generator:
    """A CPU ``torch.Generator`` for one random stream of one step on one rank."""
    g = torch.Generator()
    g.manual_seed(derive_seed(seed, step, rank, stream))
    return g


def randint_below(g: torch.Generator, high: int) -> int:
    """Uniform integer in [0, high)."""
    return int(torch.randint(high, (), generator=g)) if high > 1 else 0


# Real photos are addressed by a uniform index in [0, BIG_INDEX) (item i is a fixed function of
# (seed, i)), so a per-step random index makes their stream deterministic and resumable.
BIG_INDEX = 2**62
