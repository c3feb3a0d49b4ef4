"""How much of a model's diffuse error is a wrong level, per validation material?

For each model and each validation photo (``configs/split.json``, flash and natural light, the
photos ``make eval`` scores), the diffuse map is predicted the way capture predicts it
(``evaluation.predict_maps``, at the model's advised tile unless ``--tile`` is given) and three
numbers are reported:

- ``rmse``: the diffuse RMSE ``make eval`` reports (linear albedo, clipped to [0, 1]);
- ``level``: mean predicted albedo over mean true albedo (1 is right; the photo only fixes the
  albedo up to the unknown light and exposure, so a model must take the level from what the photo
  shows, not from what the material looks like);
- ``gained``: the RMSE after the one gain that best fits the prediction to the truth (least
  squares over all pixels and channels, then clipped): what is left once the level is right.

The means over materials of ``rmse`` and ``gained`` say how much of the diffuse error the level
carries. ``--rendering`` adds the rendering RMSE ``make eval`` reports (its 5 flash renderings of
all four predicted maps against the truth's), as predicted and with the diffuse map at the best
gain: what the renderings would score if the light level of the photo were known.

    .venv/bin/python scripts/diffuse_level.py models/surfacenet-compact.onnx other.onnx
    .venv/bin/python scripts/diffuse_level.py MODEL.onnx --rendering
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def best_gain(predicted: np.ndarray, truth: np.ndarray) -> float:
    """The least-squares gain of a linear diffuse map onto the truth (both clipped to [0, 1])."""
    p = np.clip(predicted.astype(np.float64), 0.0, 1.0)
    t = np.clip(truth.astype(np.float64), 0.0, 1.0)
    pp = float((p * p).sum())
    return float((p * t).sum()) / pp if pp > 0 else 1.0


def level_errors(predicted: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """``rmse``, ``level`` and ``gained`` (module docstring) of one ``(H, W, 3)`` linear diffuse map."""
    p = np.clip(predicted.astype(np.float64), 0.0, 1.0)
    t = np.clip(truth.astype(np.float64), 0.0, 1.0)
    rmse = float(np.sqrt(((p - t) ** 2).mean()))
    gain = best_gain(p, t)
    gained = float(np.sqrt(((np.clip(p * gain, 0.0, 1.0) - t) ** 2).mean()))
    level = float(p.mean() / t.mean()) if t.mean() > 0 else float("nan")
    return {"rmse": rmse, "level": level, "gained": gained}


def rendering_errors(predicted: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> dict[str, float]:
    """``rendering`` and ``rendering_gained`` (module docstring) of one material's maps
    (``{map: (H, W, C) float32}`` in the conventions, as :func:`evaluation.predict_maps` returns)."""
    import torch

    from surfacenet_cli.training import metrics
    from surfacenet_cli.training.evaluation import maps_tensor as tensor

    gained = dict(predicted)
    gained["diffuse"] = np.clip(predicted["diffuse"] * best_gain(predicted["diffuse"], truth["diffuse"]),
                                0.0, 1.0).astype(np.float32)
    target = tensor(truth)
    with torch.no_grad():
        renders = metrics.eval_renders(target).expand(2, -1, -1, -1, -1)
        both = metrics.rendering_rmse(torch.cat([tensor(predicted), tensor(gained)]), target.expand(2, -1, -1, -1),
                                      target_renders=renders)
    return {"rendering": float(both[0]), "rendering_gained": float(both[1])}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="+", help="ONNX generators")
    parser.add_argument("--data", default=str(REPO.parent / "shared" / "data"))
    parser.add_argument("--split", default=str(REPO / "configs" / "split.json"))
    parser.add_argument("--lighting", default="flash,natural")
    parser.add_argument("--tile", type=int, default=None, help="default: each model's advice")
    parser.add_argument("--overlap", type=int, default=None)
    parser.add_argument("--rendering", action="store_true",
                        help="also the rendering RMSE, as predicted and with the diffuse at the best gain")
    parser.add_argument("--json-out", default=None)
    args = parser.parse_args()

    from surfacenet_cli.session import load_generator
    from surfacenet_cli.training.evaluation import build_eval_set, predict_maps

    generators = {Path(m).stem: load_generator(m) for m in args.models}
    records = []
    for lighting in args.lighting.split(","):
        for sample in build_eval_set(args.data, split=args.split, lighting=lighting):
            truth = sample.maps["diffuse"]
            cells = [f"{lighting:7s} {sample.name[:28]:28s} true mean {truth.mean():.3f}"]
            for name, generator in generators.items():
                maps = predict_maps(generator, sample.photo, tile=args.tile, overlap=args.overlap)
                e = level_errors(maps["diffuse"], truth)
                cell = f"{name} {e['rmse']:.3f} level {e['level']:.2f} gained {e['gained']:.3f}"
                if args.rendering:
                    e |= rendering_errors(maps, sample.maps)
                    cell += f" rendering {e['rendering']:.3f} gained {e['rendering_gained']:.3f}"
                records.append({"lighting": lighting, "name": sample.name, "model": name, **e})
                cells.append(cell)
            print(" | ".join(cells), flush=True)
    keys = ["rmse", "gained", *(["rendering", "rendering_gained"] if args.rendering else [])]
    print(f"\nmeans over materials ({' / '.join(keys)})")
    for lighting in args.lighting.split(","):
        for name in generators:
            rows = [r for r in records if r["lighting"] == lighting and r["model"] == name]
            print(f"{lighting:7s} {name:24s} " + " / ".join(f"{np.mean([r[k] for r in rows]):.4f}" for k in keys))
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(records, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
