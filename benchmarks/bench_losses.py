"""Milliseconds per MS-SSIM forward + backward: the old autograd implementation vs the new one.

Times ``ms_ssim_per_channel(x, y).mean().backward()`` on a ``(batch, 10, S, S)`` float32 batch in
[0, 1] (the 10 map channels of the supervised loss; gradient w.r.t. ``x`` only, as in training)
for the autograd version on pytorch-msssim's ``_ssim``
(:mod:`surfacenet_cli.training._msssim_reference`, "old") and
:func:`surfacenet_cli.training.losses.ms_ssim_per_channel` ("new"). After warm-up, the two are
run alternately (old, new, old, new, ...), so that both see the same load on a shared machine;
the table gives the median wall time of each, the ratio of the medians, the median of the
per-round ratios old/new (the more robust number when other processes compete for the cores),
and the median process CPU time (all threads; with 1 thread it ignores time spent descheduled).
Prints a Markdown table.

    python benchmarks/bench_losses.py [--sizes 128,192,256] [--threads 1,2] [--repeats 7] [--batch 6]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from surfacenet_cli.training._msssim_reference import reference_ms_ssim_per_channel  # noqa: E402
from surfacenet_cli.training.losses import ms_ssim_per_channel  # noqa: E402


def _once(fn, x: torch.Tensor, y: torch.Tensor) -> tuple[float, float]:
    """(wall ms, process CPU ms) of one forward + backward."""
    x.grad = None
    wall, cpu = time.perf_counter(), time.process_time()
    fn(x, y).mean().backward()
    return (time.perf_counter() - wall) * 1e3, (time.process_time() - cpu) * 1e3


def bench(size: int, *, batch: int, repeats: int, warmup: int) -> dict:
    g = torch.Generator().manual_seed(size)
    y = torch.rand(batch, 10, size, size, generator=g)
    x = (y + 0.1 * torch.randn(y.shape, generator=g)).clamp(0, 1).requires_grad_(True)
    for _ in range(warmup):
        _once(reference_ms_ssim_per_channel, x, y)
        _once(ms_ssim_per_channel, x, y)
    old, new = [], []
    for _ in range(repeats):
        old.append(_once(reference_ms_ssim_per_channel, x, y))
        new.append(_once(ms_ssim_per_channel, x, y))
    return {"old": statistics.median(o[0] for o in old), "new": statistics.median(n[0] for n in new),
            "ratio": statistics.median(o[0] / n[0] for o, n in zip(old, new, strict=True)),
            "old_cpu": statistics.median(o[1] for o in old), "new_cpu": statistics.median(n[1] for n in new)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="128,192,256")
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--batch", type=int, default=6)
    args = parser.parse_args()
    load = os.getloadavg()[0]
    print(f"torch {torch.__version__}, batch {args.batch} x 10 channels, float32, median of {args.repeats} "
          f"after {args.warmup} warm-up, load average {load:.1f} at start\n")
    print("| threads | size | old ms | new ms | speed-up (medians) | speed-up (interleaved, median of old/new) "
          "| old CPU ms | new CPU ms |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for threads in (int(t) for t in args.threads.split(",")):
        torch.set_num_threads(threads)
        for size in (int(s) for s in args.sizes.split(",")):
            r = bench(size, batch=args.batch, repeats=args.repeats, warmup=args.warmup)
            print(f"| {threads} | {size}² | {r['old']:.1f} | {r['new']:.1f} | {r['old'] / r['new']:.2f}x "
                  f"| {r['ratio']:.2f}x | {r['old_cpu']:.1f} | {r['new_cpu']:.1f} |", flush=True)
    print(f"\nload average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
