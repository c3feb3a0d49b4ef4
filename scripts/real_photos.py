"""A model's maps on real photos, as numbers: the failure modes seen by eye, measured.

There is no ground truth for real photos, so this reports properties that a plausible material
has and that past models got wrong, per photo and as means:

* ``smooth``: share of roughness pixels below 0.1. Continued training put black, mirror-smooth
  blobs at flash highlights, which relight as sharp false reflections;
* ``roughness``: mean roughness;
* ``chroma``: chroma of the mean diffuse colour over the chroma of the mean photo colour (both
  linear, chroma = (max - min) / max). Near 1 keeps the colour; well below 1 is the drift of
  saturated colours to brown or grey;
* ``metal``: share of pixels whose specular luminance exceeds 0.25 (a metal's specular is its
  colour; a dielectric's is about 0.04);
* ``rerender``: self-consistency, the sRGB RMSE of the photo against its maps re-rendered under
  the co-located flash fitted to it (``training.flash_fit``, at 256 px on the long side), beside
  ``rerender_baseline``, the same for the trivial maps (the photo as diffuse, flat normals,
  roughness 0.5, specular 0.04), and their ratio ``rerender_ratio`` (below 1: the maps explain
  the photo better than the baseline does). Needs torch (the ``[train]`` extra).

    .venv/bin/python scripts/real_photos.py models/surfacenet-compact.onnx            # holdout
    .venv/bin/python scripts/real_photos.py MODEL.onnx --all --sheets /tmp/sheets     # + relit sheets

Photos come from ``../shared/data/real`` (the split's ``real_holdout`` list by default); maps
from capture's tiling. Contact sheets (``--sheets``) are for looking at, never for committing.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from surfacenet_cli.colorspace import REC709_LUMA

REPO = Path(__file__).resolve().parents[1]
SMOOTH_BELOW = 0.1
METAL_ABOVE = 0.25


def _chroma(rgb: np.ndarray) -> float:
    top = float(rgb.max())
    return 0.0 if top <= 1e-8 else (top - float(rgb.min())) / top


def map_stats(photo_linear: np.ndarray, maps: dict[str, np.ndarray]) -> dict[str, float]:
    """Statistics of estimated maps. ``photo_linear``: ``(H, W, 3)`` linear; ``maps`` in the
    conventions (``roughness`` ``(H, W, 1)``, ``diffuse`` / ``specular`` ``(H, W, 3)``, linear)."""
    photo_linear = np.asarray(photo_linear, dtype=np.float64)
    rough = np.asarray(maps["roughness"], dtype=np.float64)
    diffuse = np.asarray(maps["diffuse"], dtype=np.float64)
    specular = np.asarray(maps["specular"], dtype=np.float64)
    photo_chroma = _chroma(photo_linear.reshape(-1, 3).mean(0))
    return {
        "smooth": float((rough < SMOOTH_BELOW).mean()),
        "roughness": float(rough.mean()),
        "chroma": _chroma(diffuse.reshape(-1, 3).mean(0)) / photo_chroma if photo_chroma > 1e-3 else 1.0,
        "metal": float((specular @ np.array(REC709_LUMA) > METAL_ABOVE).mean()),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", help="exported ONNX generator")
    parser.add_argument("--data", default=str(REPO.parent / "shared" / "data" / "real"))
    parser.add_argument("--split", default=str(REPO / "configs" / "split.json"))
    parser.add_argument("--all", action="store_true", help="every photo, not only the split's real_holdout")
    parser.add_argument("--sheets", default=None, metavar="DIR", help="also write relit contact sheets here")
    parser.add_argument("--tile", type=int, default=None)
    parser.add_argument("--overlap", type=int, default=None)
    parser.add_argument("--json-out", default=None)
    args = parser.parse_args()

    from surfacenet_cli import io as sio
    from surfacenet_cli.capture import estimate_maps
    from surfacenet_cli.session import load_generator
    from surfacenet_cli.training.flash_fit import fit_flash, trivial_maps
    from surfacenet_cli.training.materials import stack_maps

    root = Path(args.data)
    if args.all:
        photos = sorted(p for p in root.rglob("*") if sio.is_readable_image(p))
    else:
        photos = [root / name for name in json.loads(Path(args.split).read_text())["real_holdout"]]
    generator = load_generator(args.model, threads=2)
    rows = []
    for path in photos:
        photo = sio.read_image(path)
        maps, _ = estimate_maps(generator, photo.copy(), tile=args.tile, overlap=args.overlap)
        row = {"photo": str(path.relative_to(root)), **map_stats(photo, maps)}
        fit, base = fit_flash(photo, stack_maps(maps)), fit_flash(photo, trivial_maps(photo))
        row.update(rerender=fit.rmse, rerender_baseline=base.rmse, rerender_ratio=fit.rmse / max(base.rmse, 1e-9),
                   flash=[round(v, 4) for v in fit.position])
        rows.append(row)
        print(f"{row['photo'][:44]:44s} smooth {row['smooth']:.4f} roughness {row['roughness']:.3f} "
              f"chroma {row['chroma']:.2f} metal {row['metal']:.3f} rerender {row['rerender']:.4f} "
              f"(baseline {row['rerender_baseline']:.4f})", flush=True)
        if args.sheets:
            _sheet(maps, photo, Path(args.sheets) / f"{path.stem}.png")
    mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k not in ("photo", "flash")}
    print(f"mean of {len(rows)}: smooth {mean['smooth']:.4f} roughness {mean['roughness']:.3f} "
          f"chroma {mean['chroma']:.2f} metal {mean['metal']:.3f} rerender {mean['rerender']:.4f} "
          f"(baseline {mean['rerender_baseline']:.4f}, ratio {mean['rerender_ratio']:.2f})")
    if args.json_out:
        Path(args.json_out).write_text(json.dumps({"mean": mean, "photos": rows}, indent=1) + "\n")
    return 0


def _sheet(maps: dict[str, np.ndarray], photo_linear: np.ndarray, target: Path) -> None:
    from surfacenet_cli.colorspace import linear_to_srgb
    from surfacenet_cli.training.materials import MaterialSample
    from surfacenet_cli.training.preview import contact_sheet, write_png

    target.parent.mkdir(parents=True, exist_ok=True)
    sheet = contact_sheet(MaterialSample(name=target.stem, maps=maps), photo=linear_to_srgb(photo_linear),
                          size=256, flash=3, natural=2)
    write_png(target, sheet)


if __name__ == "__main__":
    raise SystemExit(main())
