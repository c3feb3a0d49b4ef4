"""Is there a tile grid in the maps? Seam-step ratios of whole photos, with and without levelling.

Per photo, model and levelling setting, each map's tile-seam blockiness
(:func:`surfacenet_cli.seams.seam_steps`: the mean level step across the tile seams, beyond the
cross-fade and averaged along each seam segment, over the same at tile middles; ~1 means no
grid), on the capture grid of the given tile advice. Photos: the real highres photos
(``real/highres``) and validation materials laid out as phone photos (``surfacenet eval``'s
``phone`` lighting: the 256² material tiled 4x4 and shot whole, 1024²), whose maps are also
scored against the truth (``metrics.map_rmse``, as ``surfacenet eval`` reports them).

    .venv/bin/python scripts/tile_grid.py 0.2.1=models/surfacenet-compact.onnx long-run=/tmp/longrun.onnx \\
        --tile 128 --overlap 32 --materials 6
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
MAPS = ("diffuse", "normal", "roughness", "specular")


def _photos(args) -> list[tuple[str, np.ndarray, dict | None]]:
    """``(name, linear photo, truth maps or None)``: the real photos, then the phone photos."""
    from surfacenet_cli.colorspace import srgb_to_linear
    from surfacenet_cli.io import read_image

    out = []
    for path in sorted(Path(args.data, "real", "highres").glob("*.png")) if args.real else []:
        out.append((path.stem, read_image(path), None))
    if args.materials:
        from surfacenet_cli.training.evaluation import build_eval_set, read_split

        split = read_split(args.split)["validation"]
        # Alternate the two sets so that a few materials come from both.
        names = [(g, n) for pair in zip(split["des19"], split["pbr"], strict=False) for g, n in zip(("des19", "pbr"), pair,
                                                                                                   strict=True)]
        names += [("pbr", n) for n in split["pbr"][len(split["des19"]):]]
        chosen: dict[str, list[str]] = {}
        for group, name in names[: args.materials]:
            chosen.setdefault(group, []).append(name)
        samples = build_eval_set(args.data, split={"validation": chosen}, lighting="phone",
                                 on_skip=lambda m: print(m, file=sys.stderr))
        for s in samples:
            photo = srgb_to_linear(np.clip(s.photo, 0.0, 1.0)).astype(np.float32)
            out.append((f"{s.group}/{s.name}", photo, dict(s.maps)))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="+", help="LABEL=PATH of ONNX generators")
    parser.add_argument("--data", default=str(REPO.parent / "shared" / "data"))
    parser.add_argument("--split", default=str(REPO / "configs" / "split.json"))
    parser.add_argument("--tile", type=int, default=128)
    parser.add_argument("--overlap", type=int, default=32)
    parser.add_argument("--materials", type=int, default=6, help="validation materials as phone photos (0: none)")
    parser.add_argument("--no-real", dest="real", action="store_false", help="leave out real/highres")
    parser.add_argument("--levels", default="off,on", help="levelling settings to run: off, on")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json-out", default=None)
    args = parser.parse_args()

    from surfacenet_cli.capture import estimate_maps
    from surfacenet_cli.seams import seam_steps
    from surfacenet_cli.session import load_generator

    models = [(label, load_generator(path, threads=args.threads))
              for label, path in (m.split("=", 1) for m in args.models)]
    levels = [{"off": False, "on": True}[v] for v in args.levels.split(",")]
    rows = []
    photos = _photos(args)
    print(f"tiles {args.tile}/{args.overlap}; ratio = seam step / tile-middle step (1: no grid); "
          "rmse: metrics.map_rmse against the truth", file=sys.stderr)
    header = "| photo | model | level | " + " | ".join(MAPS) + " | rmse " + " / ".join(m[:4] for m in MAPS) + " |"
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    for name, photo, truth in photos:
        if truth is not None:
            # The true maps on the same grid: what the statistic gives a map without a tile grid.
            from surfacenet_cli.capture import pass_grids

            grid = pass_grids(models[0][1], *photo.shape[:2], tile=args.tile, overlap=args.overlap)[0]
            ratios = {m: seam_steps(truth[m], grid).ratio for m in MAPS}
            rows.append({"photo": name, "model": "truth", "level": False, "ratio": ratios, "rmse": None})
            print(f"| {name} | truth | | " + " | ".join(f"{ratios[m]:.2f}" for m in MAPS) + " | |", flush=True)
        for label, generator in models:
            for level in levels:
                start = time.perf_counter()
                maps, grid = estimate_maps(generator, np.array(photo), tile=args.tile, overlap=args.overlap,
                                           level=level)
                seconds = time.perf_counter() - start
                ratios = {m: seam_steps(maps[m], grid).ratio for m in MAPS}
                rmse = None
                if truth is not None:
                    from surfacenet_cli.training import metrics as M
                    from surfacenet_cli.training.evaluation import maps_tensor

                    values = M.map_rmse(maps_tensor({m: np.asarray(v) for m, v in maps.items()}), maps_tensor(truth))
                    rmse = {m: float(values[m].mean()) for m in MAPS}
                rows.append({"photo": name, "model": label, "level": level, "ratio": ratios, "rmse": rmse,
                             "seconds": round(seconds, 2), "grid": [len(grid.rows.starts), len(grid.cols.starts)]})
                err = " / ".join(f"{rmse[m]:.4f}" for m in MAPS) if rmse else ""
                print(f"| {name} | {label} | {'on' if level else 'off'} | "
                      + " | ".join(f"{ratios[m]:.2f}" for m in MAPS) + f" | {err} |", flush=True)
    # Means over the phone photos (the real ones have no truth) and over the real ones.
    for kind, pick in (("real (mean)", lambda r: r["rmse"] is None), ("phone (mean)", lambda r: r["rmse"] is not None)):
        for label, _ in models:
            for level in levels:
                sel = [r for r in rows if pick(r) and r["model"] == label and r["level"] == level
                       and "seconds" in r]
                if not sel:
                    continue
                ratio = {m: float(np.mean([r["ratio"][m] for r in sel])) for m in MAPS}
                err = ""
                if sel[0]["rmse"] is not None:
                    err = " / ".join(f"{np.mean([r['rmse'][m] for r in sel]):.4f}" for m in MAPS)
                print(f"| **{kind}** | {label} | {'on' if level else 'off'} | "
                      + " | ".join(f"{ratio[m]:.2f}" for m in MAPS) + f" | {err} |")
    if args.json_out:
        Path(args.json_out).write_text(json.dumps({"tile": [args.tile, args.overlap], "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
