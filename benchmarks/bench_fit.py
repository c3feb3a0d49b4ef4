"""Fitting benchmark: wall time and peak memory of ``capture-set`` on a 5-photo set and of ``capture --refine``.

Targets (issue 28, on 2 cores): a 5-photo set at 1024² in at most 3 min; one 2048² photo refined in at
most 2 min; photos up to 2048² within 4 GB (a 5-photo set at 2048² is run for its memory).

* **set**: a procedural material (``surfacenet_cli.training.procedural``, planks, 1024²) shot as 5
  rectified flash photos from phone poses (:func:`surfacenet_cli.fitting.synthetic.draw_poses`),
  written as PNGs with their ``cameras.json``; ``surfacenet capture-set FOLDER`` runs in a fresh
  subprocess (network start, fit, writing the maps and fit.json).
* **refine**: one 2048² flash photo of the same family; ``surfacenet capture PHOTO --refine``
  beside plain ``surfacenet capture PHOTO`` (the network alone), each in a fresh subprocess.

Peak memory is the child's ``VmHWM`` (its resident high-water mark): interpreter, torch, onnxruntime,
the photos and the fit. Run on a quiet machine (training paused): the numbers are wall-clock.

Usage::

    python benchmarks/bench_fit.py [--set-size 1024] [--refine-size 2048] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
SET_LIMIT_S = 180.0
REFINE_LIMIT_S = 120.0
MEMORY_LIMIT_MB = 4096.0


def _material(size: int, seed: int):
    import torch

    from surfacenet_cli.training.procedural.material import generate_material, to_svbrdf_array

    maps = to_svbrdf_array(generate_material(seed, size, "planks"))
    return torch.from_numpy(np.ascontiguousarray(maps))[None].float()  # (10, H, W) channels-first already


def _save_png(path: Path, srgb) -> None:
    from PIL import Image

    Image.fromarray(np.round(np.clip(srgb, 0, 1) * 255).astype(np.uint8)).save(path)


def make_set(folder: Path, size: int, photos: int = 5, size_cm: float = 12.0) -> None:
    """``photos`` rectified flash photos of a ``size``² material and their cameras.json."""
    import torch

    from surfacenet_cli.fitting import synthetic as S

    g = torch.Generator().manual_seed(1)
    poses = S.draw_poses(photos, generator=g)
    shots, _ = S.shoot_rectified(_material(size, 3), poses, generator=g)
    half = size_cm / 2
    entries = []
    for i in range(photos):
        _save_png(folder / f"{i:02d}.png", shots[i].permute(1, 2, 0).numpy())
        entries.append({"file": f"{i:02d}.png", "camera_cm": [round(float(v) * half, 4) for v in poses.cameras[i]],
                        "light_cm": [round(float(v) * half, 4) for v in poses.lights[i]]})
    (folder / "cameras.json").write_text(json.dumps({"size_cm": size_cm, "photos": entries}))


def make_flash_photo(path: Path, size: int) -> None:
    """One ``size``² flash photo of a material from 1.2 photo widths above, the flash beside the lens."""
    import torch

    from surfacenet_cli.fitting import synthetic as S

    cam = torch.tensor([[0.1, -0.05, 2.4]])
    poses = S.Poses(cam, cam + torch.tensor([[0.05, 0.0, 0.0]]))
    shot, _ = S.shoot_rectified(_material(size, 4), poses, generator=torch.Generator().manual_seed(2))
    _save_png(path, shot[0].permute(1, 2, 0).numpy())


def run(args: list[str], threads: int) -> tuple[float, float, str]:
    """``surfacenet ARGS`` in a fresh subprocess: (wall seconds, peak RSS MB, stderr).

    The peak is the child's ``VmHWM`` (``/proc/PID/status``), read until it exits: ``ru_maxrss`` of a
    forked child also counts the parent's pages from before the exec."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "surfacenet_cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=env, cwd=REPO, text=True)
    peak = 0.0
    status_file = Path(f"/proc/{proc.pid}/status")
    while proc.poll() is None:
        try:
            for line in status_file.read_text().splitlines():
                if line.startswith("VmHWM:"):
                    peak = max(peak, float(line.split()[1]) / 1024.0)
        except OSError:
            pass
        time.sleep(0.05)
    wall = time.perf_counter() - t0
    out, err = proc.stdout.read(), proc.stderr.read()
    if proc.returncode != 0:
        raise SystemExit(f"bench_fit: surfacenet {' '.join(args)} failed:\n{err}{out}")
    return wall, peak, err


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--set-size", type=int, default=1024)
    parser.add_argument("--refine-size", type=int, default=2048)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--big-set", type=int, default=2048, help="also a 5-photo set of this size, for its memory "
                                                                  "(0: skip)")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        folder = tmp / "set"
        folder.mkdir()
        make_set(folder, args.set_size)
        wall, rss, err = run(["capture-set", str(folder), "-o", str(tmp / "set_out"), "-q", "--json"], args.threads)
        fit = json.loads((tmp / "set_out" / "set.fit.json").read_text())["fit"]
        rows.append(("capture-set, 5 photos", f"{args.set_size}²", wall, rss, SET_LIMIT_S,
                     f"{fit['iterations']} steps, fit {fit['seconds']:.0f} s, rmse {fit['rmse_start']:.4f} -> "
                     f"{fit['rmse']:.4f}"))
        if args.big_set:
            big = tmp / "big"
            big.mkdir()
            make_set(big, args.big_set)
            wall, rss, _ = run(["capture-set", str(big), "-o", str(tmp / "big_out"), "-q"], args.threads)
            fit = json.loads((tmp / "big_out" / "big.fit.json").read_text())["fit"]
            rows.append(("capture-set, 5 photos", f"{args.big_set}²", wall, rss, math.nan,
                         f"{fit['iterations']} steps, fit {fit['seconds']:.0f} s (memory target only)"))
        photo = tmp / "flash.png"
        make_flash_photo(photo, args.refine_size)
        wall_plain, rss_plain, _ = run(["capture", str(photo), "-o", str(tmp / "plain"), "-q"], args.threads)
        rows.append(("capture (network alone)", f"{args.refine_size}²", wall_plain, rss_plain, math.nan, ""))
        wall, rss, _ = run(["capture", str(photo), "-o", str(tmp / "refined"), "--refine", "-q", "--json"], args.threads)
        rows.append(("capture --refine", f"{args.refine_size}²", wall, rss, REFINE_LIMIT_S,
                     f"+{wall - wall_plain:.0f} s over the network alone"))
    print(f"{'what':26s} {'size':>7s} {'wall s':>8s} {'peak MB':>8s} {'limit s':>8s}  notes")
    failed = False
    for what, size, wall, rss, limit, notes in rows:
        over = (not math.isnan(limit) and wall > limit) or rss > MEMORY_LIMIT_MB
        failed |= over
        limit_text = "" if math.isnan(limit) else f"{limit:.0f}"
        print(f"{what:26s} {size:>7s} {wall:8.1f} {rss:8.0f} {limit_text:>8s}  {notes}{'  OVER' if over else ''}")
    print(f"memory limit {MEMORY_LIMIT_MB:.0f} MB; {os.cpu_count()} CPUs; threads {args.threads}")
    if failed:
        sys.exit(1)


if __name__ == "__main__":
    main()
