"""Throughput of the procedural material generator on ONE core (target: >= 20 materials/s at 256²).

    python benchmarks/bench_synth.py [--count 100] [--size 256] [--target 20]

Pins numpy's BLAS/FFT to one thread before importing it, draws ``--count`` random materials
(random families, the default mixing probability), prints materials per CPU second (the time this
single-threaded process spent on a core, so a busy machine does not skew it), the wall-clock rate
and CPU ms per family,
and exits 1 when the overall rate is below ``--target``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402

from surfacenet_cli.training.procedural import FAMILIES, generate_material  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=100)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--target", type=float, default=20.0, help="materials/s required")
    args = parser.parse_args()

    generate_material(10**6, args.size)  # warm caches (interpolation matrices, FFT plans)
    per_family: dict[str, list[float]] = defaultdict(list)
    start, cpu_start = time.perf_counter(), time.process_time()
    for seed in range(args.count):
        t0 = time.process_time()
        m = generate_material(seed, args.size)
        per_family[m.family].append(time.process_time() - t0)
    elapsed = time.perf_counter() - start
    cpu = time.process_time() - cpu_start
    # CPU time of this single-threaded process = time on one core, robust to a busy machine.
    rate = args.count / cpu

    for name in FAMILIES:
        times = per_family.get(name, [])
        if times:
            print(f"  {name:16s} {1000 * sum(times) / len(times):6.1f} ms/material  (n={len(times)})")
    print(f"  wall clock: {args.count / elapsed:.1f} materials/s (lower when other processes share the core)")
    print(f"procedural materials at {args.size}², one core: {rate:.1f} materials/s per CPU second "
          f"({1000 / rate:.1f} ms each, {args.count} random draws incl. mixing; target >= {args.target:g})")
    return 0 if rate >= args.target else 1


if __name__ == "__main__":
    sys.exit(main())
