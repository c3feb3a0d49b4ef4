"""Capture benchmark: wall time and peak memory of ``surfacenet capture`` per photo size.

Each size runs in a fresh ``python -m surfacenet_cli capture`` subprocess on a synthetic JPEG,
so the peak resident set size (``ru_maxrss`` of that child, from ``os.wait4``) is the whole
command's: interpreter, onnxruntime, the photo, the blend accumulator, the tile batch and the
writers. ``capture s`` is the time the command reports for the photo itself (read, tiles, blend,
write); ``wall s`` adds start-up and model loading.

Usage::

    python benchmarks/bench_capture.py --model models/surfacenet-compact.onnx [--big] [--threads N]
    python benchmarks/bench_capture.py --model models/surfacenet-compact.onnx \
        --model 1896c16:models/surfacenet-compact.onnx      # beside the model of a commit (0.2.1)

Sizes 512², 1024², 2048², 4096² (and 8192² with ``--big``). With several ``--model`` (a path, or
``REV:PATH`` for the file as a git commit has it), every size runs each model in turn, each at
its own tile advice unless ``--tile``/``--overlap`` say otherwise, and a last table gives each
model's capture time and peak RSS as a ratio to the first model's. Exits 1 with a message when a
model file does not exist.
"""

from __future__ import annotations

import argparse
import hashlib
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


def resolve_model(spec: str, tmp: Path) -> Path:
    """``PATH``, or ``REV:PATH`` extracted from git into ``tmp``; SystemExit with a message when absent."""
    path = Path(spec)
    if path.is_file():
        return path
    rev, sep, inner = spec.partition(":")
    if sep and rev and inner:
        blob = subprocess.run(["git", "show", f"{rev}:{inner}"], cwd=REPO, capture_output=True)
        if blob.returncode == 0:
            out = tmp / f"{rev}_{Path(inner).name}"
            out.write_bytes(blob.stdout)
            return out
        raise SystemExit(f"bench_capture: model {spec}: not in git ({blob.stderr.decode().strip()})")
    raise SystemExit(f"bench_capture: model {spec} does not exist; train and export one first (or pass --model PATH)")


def model_advice(path: Path) -> str:
    """The model's tile advice as ``tile/overlap`` (read from its contract, numpy-only)."""
    from surfacenet_cli.session import load_generator

    generator = load_generator(path, threads=1)
    return f"{generator.contract.tile_size}/{generator.contract.tile_overlap}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", action="append", required=True,
                        help="ONNX generator to benchmark: a path or REV:PATH (repeat to compare; ratios to the first)")
    parser.add_argument("--big", action="store_true", help="also run 8192x8192")
    parser.add_argument("--sizes", type=int, nargs="*", help="override the sizes (pixels per side)")
    parser.add_argument("--threads", type=int, default=0, help="onnxruntime threads (0: all cores)")
    parser.add_argument("--tile", type=int, help="passed to capture")
    parser.add_argument("--overlap", type=int, help="passed to capture")
    parser.add_argument("--batch", type=int, help="passed to capture")
    parser.add_argument("--format", default="png", help="output format passed to capture (default png)")
    args = parser.parse_args(argv)

    sizes = tuple(args.sizes) if args.sizes else SIZES + (BIG if args.big else ())
    extra = ["--threads", str(args.threads), "--format", args.format]
    for flag in ("tile", "overlap", "batch"):
        if getattr(args, flag) is not None:
            extra += [f"--{flag}", str(getattr(args, flag))]

    with tempfile.TemporaryDirectory(prefix="bench_capture_") as tmp:
        tmp_path = Path(tmp)
        try:
            resolved = [resolve_model(spec, tmp_path) for spec in args.model]
        except SystemExit as exc:
            print(exc, file=sys.stderr)
            return 1
        # The same file twice (the shipped model is still the baseline) is timed once.
        specs, models, seen = [], [], set()
        for spec, model in zip(args.model, resolved, strict=True):
            digest = hashlib.sha256(model.read_bytes()).hexdigest()
            if digest in seen:
                print(f"model {spec} is the same file as an earlier --model; timed once")
                continue
            seen.add(digest)
            specs.append(spec)
            models.append(model)
        print(f"format {args.format}, threads {args.threads or 'all'} of {os.cpu_count()} CPUs")
        for k, (spec, model) in enumerate(zip(specs, models, strict=True)):
            print(f"model {k + 1}: {spec} ({model.stat().st_size / 2**20:.1f} MiB, tile advice {model_advice(model)})")
        header = (f"{'size':>11} {'model':>6} {'tiles':>6} {'wall s':>8} {'capture s':>10} {'Mpx/s':>7} "
                  f"{'peak RSS MiB':>13}")
        print(header)
        print("-" * len(header))
        rows: dict[int, list[dict]] = {}
        for size in sizes:
            photo = tmp_path / f"photo_{size}.jpg"
            synthetic_photo(photo, size)
            mpx = size * size / 1e6
            for k, model in enumerate(models):
                row = run_one(photo, tmp_path / f"out_{size}_{k}", model, extra)
                rows.setdefault(size, []).append(row)
                print(f"{f'{size}x{size}':>11} {k + 1:>6} {row['tiles']:>6} {row['wall']:>8.2f} "
                      f"{row['capture']:>10.2f} {mpx / row['capture']:>7.2f} {row['rss_mib']:>13.0f}", flush=True)
            photo.unlink()
    if len(models) > 1:
        print("\nratio to model 1 (capture s, peak RSS):")
        for size, per_model in rows.items():
            first = per_model[0]
            ratios = "  ".join(f"model {k + 1}: {row['capture'] / first['capture']:.2f}x time, "
                               f"{row['rss_mib'] / first['rss_mib']:.2f}x RSS"
                               for k, row in enumerate(per_model) if k > 0)
            print(f"{f'{size}x{size}':>11}  {ratios}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
