"""Capture benchmark: wall time and peak memory of ``surfacenet capture`` per photo size.

Each size runs in a fresh ``python -m surfacenet_cli capture`` subprocess on a synthetic JPEG,
so the peak resident set size (``ru_maxrss`` of that child, from ``os.wait4``) is the whole
command's: interpreter, onnxruntime, the photo, the blend accumulator, the tile batch and the
writers. ``capture s`` is the time the command reports for the photo itself (read, tiles, blend,
write); ``wall s`` adds start-up and model loading.

Usage::

    python benchmarks/bench_capture.py --model models/surfacenet-compact.onnx [--big] [--threads N]

Sizes 512², 1024², 2048², 4096² (and 8192² with ``--big``). Exits 1 with a message when the model
file does not exist.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
SIZES = (512, 1024, 2048, 4096)
BIG = (8192,)


def synthetic_photo(path: Path, size: int, seed: int = 0) -> None:
    """A ``size x size`` 8-bit JPEG with structure at several scales (not flat, not white noise)."""
    import OpenImageIO as oiio

    rng = np.random.default_rng(seed)
    img = np.zeros((size, size, 3), np.float32)
    for cells in (4, 16, 64):
        coarse = rng.uniform(0, 1, size=(cells, cells, 3)).astype(np.float32)
        rep = -(-size // cells)
        img += np.kron(coarse, np.ones((rep, rep, 1), np.float32))[:size, :size] / 3
    img += rng.normal(0, 0.03, size=(size, 1, 1)).astype(np.float32)
    pixels = np.clip(img * 255, 0, 255).astype(np.uint8)
    spec = oiio.ImageSpec(size, size, 3, "uint8")
    spec.attribute("Compression", "jpeg:92")
    out = oiio.ImageOutput.create(str(path))
    if out is None or not out.open(str(path), spec) or not out.write_image(pixels):
        raise SystemExit(f"bench_capture: cannot write {path}: {oiio.geterror()}")
    out.close()


def run_one(photo: Path, out_dir: Path, model: Path, extra: list[str]) -> dict:
    cmd = [sys.executable, "-m", "surfacenet_cli", "capture", str(photo), "--model", str(model),
           "-o", str(out_dir), "--quiet", "--json", *extra]
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    # Read the pipes before waiting so a chatty child cannot block; wait4 gives this child's rusage.
    stdout, stderr = proc.stdout.read(), proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"bench_capture: capture failed on {photo} (exit {proc.returncode}): {stderr.strip()}")
    record = json.loads(stdout.splitlines()[-1])
    return {"wall": wall, "capture": record["seconds"], "tiles": record["tiles"],
            "rss_mib": usage.ru_maxrss / 1024.0}  # Linux: ru_maxrss is in KiB


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, required=True, help="ONNX generator to benchmark")
    parser.add_argument("--big", action="store_true", help="also run 8192x8192")
    parser.add_argument("--sizes", type=int, nargs="*", help="override the sizes (pixels per side)")
    parser.add_argument("--threads", type=int, default=0, help="onnxruntime threads (0: all cores)")
    parser.add_argument("--tile", type=int, help="passed to capture")
    parser.add_argument("--overlap", type=int, help="passed to capture")
    parser.add_argument("--batch", type=int, help="passed to capture")
    parser.add_argument("--format", default="png", help="output format passed to capture (default png)")
    args = parser.parse_args(argv)

    if not args.model.is_file():
        print(f"bench_capture: model {args.model} does not exist; train and export one first "
              f"(or pass --model PATH)", file=sys.stderr)
        return 1
    sizes = tuple(args.sizes) if args.sizes else SIZES + (BIG if args.big else ())
    extra = ["--threads", str(args.threads), "--format", args.format]
    for flag in ("tile", "overlap", "batch"):
        if getattr(args, flag) is not None:
            extra += [f"--{flag}", str(getattr(args, flag))]

    print(f"model {args.model} ({args.model.stat().st_size / 2**20:.1f} MiB), format {args.format}, "
          f"threads {args.threads or 'all'} of {os.cpu_count()} CPUs")
    header = f"{'size':>11} {'tiles':>6} {'wall s':>8} {'capture s':>10} {'Mpx/s':>7} {'peak RSS MiB':>13}"
    print(header)
    print("-" * len(header))
    with tempfile.TemporaryDirectory(prefix="bench_capture_") as tmp:
        tmp_path = Path(tmp)
        for size in sizes:
            photo = tmp_path / f"photo_{size}.jpg"
            synthetic_photo(photo, size)
            row = run_one(photo, tmp_path / f"out_{size}", args.model, extra)
            mpx = size * size / 1e6
            print(f"{f'{size}x{size}':>11} {row['tiles']:>6} {row['wall']:>8.2f} {row['capture']:>10.2f} "
                  f"{mpx / row['capture']:>7.2f} {row['rss_mib']:>13.0f}", flush=True)
            photo.unlink()
    return 0


if __name__ == "__main__":
    sys.exit(main())
