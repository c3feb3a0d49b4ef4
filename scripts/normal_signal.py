"""How much real relief an exported model's normals carry, on training or validation materials.

RMSE against the flat normal mixes two things up: relief in the wrong place and relief of the
wrong strength. This reports, per material, the model's normal RMSE next to the flat normal's,
the Pearson correlation of the predicted and true normal x/y components, and their RMS
amplitudes; then the means. A model that has learned relief has a correlation well above 0
on the materials it was trained on; one that only guesses stays near 0 whatever its RMSE.

    .venv/bin/python scripts/normal_signal.py models/surfacenet-compact.onnx --subset train
    .venv/bin/python scripts/normal_signal.py MODEL.onnx --procedural 16   # procedural materials

Photos are flash renders (``evaluation.build_eval_set``, seed 0; procedural ones through the
training renderer), maps come from capture's tiling (``evaluation.predict_maps``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def normal_signal(pred: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """``pred``, ``true``: ``(H, W, 3)`` unit normals. RMSE in the stored (n + 1) / 2 encoding."""
    pred, true = pred.astype(np.float64), true.astype(np.float64)
    flat = np.zeros_like(true)
    flat[..., 2] = 1.0
    px, tx = pred[..., :2].reshape(-1, 2), true[..., :2].reshape(-1, 2)
    corr = [float(np.corrcoef(px[:, c], tx[:, c])[0, 1]) if px[:, c].std() > 1e-6 and tx[:, c].std() > 1e-6
            else 0.0 for c in range(2)]
    return {
        "rmse": float(np.sqrt((((pred - true) / 2) ** 2).mean())),
        "rmse_flat": float(np.sqrt((((flat - true) / 2) ** 2).mean())),
        "correlation": float(np.mean(corr)),
        "amplitude": float(np.sqrt((px**2).sum(1).mean())),
        "amplitude_true": float(np.sqrt((tx**2).sum(1).mean())),
    }


def _procedural_samples(count: int, size: int):
    import torch

    from surfacenet_cli.conventions import CHANNEL_SLICES
    from surfacenet_cli.training.datasets import ProceduralDataset, render_inputs

    maker = ProceduralDataset(size=size, crop_size=size, image="none")
    for i in range(count):
        maps = maker.material(1000 + i).float()
        photo = render_inputs(maps[None], generator=torch.Generator().manual_seed(i), natural_fraction=0.0)[0]
        yield (f"procedural_{1000 + i}", photo.permute(1, 2, 0).numpy(),
               maps[CHANNEL_SLICES["normal"]].permute(1, 2, 0).numpy())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", help="exported ONNX generator")
    parser.add_argument("--subset", default="train", help="split subset (train or validation)")
    parser.add_argument("--split", default=str(REPO / "configs" / "split.json"))
    parser.add_argument("--data", default=str(REPO.parent / "shared" / "data"))
    parser.add_argument("--procedural", type=int, default=0, metavar="N",
                        help="use N procedural materials instead of the split")
    parser.add_argument("--tile", type=int, default=None)
    parser.add_argument("--overlap", type=int, default=None)
    parser.add_argument("--json-out", default=None)
    args = parser.parse_args()

    from surfacenet_cli.session import load_generator
    from surfacenet_cli.training.evaluation import build_eval_set, predict_maps

    generator = load_generator(args.model, threads=1)
    if args.procedural:
        samples = _procedural_samples(args.procedural, 256)
    else:
        samples = ((s.name, s.photo, s.maps["normal"]) for s in
                   build_eval_set(args.data, split=args.split, subset=args.subset, lighting="flash", size=256))
    rows = []
    for name, photo, true in samples:
        pred = predict_maps(generator, photo, tile=args.tile, overlap=args.overlap)["normal"]
        row = {"name": name, **normal_signal(pred, true)}
        rows.append(row)
        print(f"{name[:44]:44s} rmse {row['rmse']:.4f} flat {row['rmse_flat']:.4f} corr {row['correlation']:+.2f} "
              f"amplitude {row['amplitude']:.3f} / true {row['amplitude_true']:.3f}", flush=True)
    mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k != "name"}
    print(f"mean of {len(rows)}: rmse {mean['rmse']:.4f} flat {mean['rmse_flat']:.4f} "
          f"corr {mean['correlation']:+.3f} amplitude {mean['amplitude']:.3f} / true {mean['amplitude_true']:.3f}")
    if args.json_out:
        Path(args.json_out).write_text(json.dumps({"mean": mean, "materials": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
