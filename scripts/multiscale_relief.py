"""Does multi-scale capture (``--scales``) recover relief wider than the training material's?

Per validation pbr material (``configs/split.json``) and zoom ``k``: the centred ``size / k``
square of the native maps is upsampled ``k`` times to ``size`` (bilinear, normals renormalised:
the same surface seen ``k`` times closer, so the relief is ``k`` times wider in pixels and its
slopes unchanged), rendered to a flash photo (``evaluation.render_photo``, seeded per material)
and captured (``evaluation.predict_maps``) at each scale setting. Reported per material, zoom
and setting: normal RMSE in the stored (n + 1) / 2 encoding and the mean Pearson correlation of
the predicted and true normal x/y (``normal_signal.py``'s definitions), then the means.

    .venv/bin/python scripts/multiscale_relief.py models/surfacenet-compact.onnx --size 512
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MATERIALS = ("godot_tps_demo__tile_rivet_panels", "polyhaven_isometric_room__red_bricks_04",
                     "threejs_journey__roof_slates_02", "gdquest_tps_stylized__voronoi_rock_cliff",
                     "ambientcg_simonwadsack__mossyrock")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model")
    parser.add_argument("--data", default=str(REPO.parent / "shared" / "data"))
    parser.add_argument("--materials", default=",".join(DEFAULT_MATERIALS), help="pbr folder names, comma-separated")
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--zooms", default="1,2,4")
    parser.add_argument("--settings", default="1;1,2;1,2,4", help="scale settings, separated by ;")
    parser.add_argument("--json-out", default=None)
    args = parser.parse_args()

    sys.path.insert(0, str(REPO / "scripts"))
    from normal_signal import normal_signal

    from surfacenet_cli.multiscale import parse_scales
    from surfacenet_cli.session import load_generator
    from surfacenet_cli.training.evaluation import name_seed, predict_maps, render_photo, resize_maps
    from surfacenet_cli.training.materials import load_material

    generator = load_generator(args.model, threads=1)
    settings = [parse_scales(s) for s in args.settings.split(";")]
    zooms = [int(z) for z in args.zooms.split(",")]
    rows = []
    for name in args.materials.split(","):
        maps = load_material(Path(args.data) / "pbr" / name).maps
        h, w = next(iter(maps.values())).shape[:2]
        for zoom in zooms:
            side = args.size // zoom
            if side > min(h, w):
                print(f"{name}: {min(h, w)} px, too small for zoom {zoom}", file=sys.stderr)
                continue
            top, left = (h - side) // 2, (w - side) // 2
            crop = {k: v[top: top + side, left: left + side] for k, v in maps.items()}
            truth = resize_maps(crop, (args.size, args.size))
            photo = render_photo(truth, "flash", name_seed(0, name, "flash"))
            for scales in settings:
                pred = predict_maps(generator, photo, scales=scales)
                signal = normal_signal(pred["normal"], truth["normal"])
                row = {"material": name, "zoom": zoom, "scales": ",".join(map(str, scales)), **signal}
                rows.append(row)
                print(f"{name[:40]:40s} x{zoom} scales {row['scales']:7s} rmse {signal['rmse']:.4f} "
                      f"(flat {signal['rmse_flat']:.4f}) corr {signal['correlation']:+.3f} "
                      f"amp {signal['amplitude']:.3f}/{signal['amplitude_true']:.3f}", flush=True)
    print("\nmeans over materials")
    for zoom in zooms:
        for scales in settings:
            key = ",".join(map(str, scales))
            sel = [r for r in rows if r["zoom"] == zoom and r["scales"] == key]
            if sel:
                print(f"x{zoom} scales {key:7s} rmse {np.mean([r['rmse'] for r in sel]):.4f} "
                      f"flat {np.mean([r['rmse_flat'] for r in sel]):.4f} "
                      f"corr {np.mean([r['correlation'] for r in sel]):+.3f} (n={len(sel)})")
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
