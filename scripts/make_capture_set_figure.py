"""The README's capture-set picture: a set's photos, its fitted maps and the material relit, beside one photo's capture.

A procedural material (this project's generator, no third-party pictures) lies in the window of the
printed marker sheet; five phone photos of it are rendered (perspective, flash beside the lens,
:mod:`surfacenet_cli.fitting.sheet_photos`) and fitted by ``capture-set``'s library call. Rows:
the five photos; the fitted maps and the material relit under a flash that no photo used; the same
for ``surfacenet capture`` of the most frontal photo's window alone (the network); the truth.

Usage::

    python scripts/make_capture_set_figure.py -o docs/images/capture-set.jpg [--family stones] [--seed 11]
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from surfacenet_cli.capture import CaptureOptions  # noqa: E402
from surfacenet_cli.capture_set import SetOptions, capture_set, start_maps  # noqa: E402
from surfacenet_cli.conventions import CHANNEL_SLICES, MAP_NAMES  # noqa: E402
from surfacenet_cli.fitting import sheet_photos as sp  # noqa: E402
from surfacenet_cli.fitting.evaluation import fit_gain_srgb  # noqa: E402
from surfacenet_cli.fitting.fit import render_photos  # noqa: E402
from surfacenet_cli.fitting.observations import Observations  # noqa: E402
from surfacenet_cli.io import read_map  # noqa: E402
from surfacenet_cli.markers import default_sheet  # noqa: E402
from surfacenet_cli.rendering.photo import linear_to_srgb  # noqa: E402
from surfacenet_cli.session import load_generator  # noqa: E402
from surfacenet_cli.training.procedural.material import generate_material, to_svbrdf_array  # noqa: E402

CELL = 200


def _tile(image: np.ndarray) -> Image.Image:
    return Image.fromarray(np.round(np.clip(image, 0, 1) * 255).astype(np.uint8)).resize((CELL, CELL), Image.LANCZOS)


def _map_tiles(maps: torch.Tensor) -> list[Image.Image]:
    x = maps[0]
    srgb = lambda t: linear_to_srgb(t.clamp(0, 1)).permute(1, 2, 0).numpy()  # noqa: E731
    return [_tile(srgb(x[CHANNEL_SLICES["diffuse"]])), _tile(((x[CHANNEL_SLICES["normal"]] + 1) / 2).permute(1, 2, 0).numpy()),
            _tile(x[CHANNEL_SLICES["roughness"]].repeat(3, 1, 1).permute(1, 2, 0).numpy()),
            _tile(srgb(x[CHANNEL_SLICES["specular"]]))]


def _relit(maps: torch.Tensor, light_patch: torch.Tensor, gain: float) -> Image.Image:
    h, w = maps.shape[-2:]
    obs = Observations(torch.zeros(1, 3, h, w), torch.ones(1, 1, h, w), light_patch, light_patch)
    return _tile(linear_to_srgb(render_photos(maps, obs, torch.tensor([gain]))[0]).permute(1, 2, 0).numpy())


def _read_maps(folder: Path, stem: str) -> torch.Tensor:
    parts = [read_map(folder / f"{stem}_{m}.png", m) for m in MAP_NAMES]
    return torch.from_numpy(np.ascontiguousarray(np.moveaxis(np.concatenate(parts, -1), -1, 0)))[None].float()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("-o", "--output", type=Path, required=True)
    parser.add_argument("--family", default="stones")
    parser.add_argument("--seed", type=int, default=11)
    args = parser.parse_args()
    torch.set_num_threads(2)
    truth_np = to_svbrdf_array(generate_material(args.seed, 384, args.family))
    truth = torch.from_numpy(np.ascontiguousarray(truth_np))[None].float()  # (10, H, W) already
    sheet = default_sheet()
    cams = sp.draw_phone_cameras(5, rng=np.random.default_rng(args.seed), width=1200, height=900,
                                 flash_offset_mm=(8.0, 0.0))
    generator = load_generator(REPO / "models" / "surfacenet-compact.onnx")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        shots = tmp / "shots"
        shots.mkdir()
        photos = []
        for i, c in enumerate(cams):
            d = np.linalg.norm(c.camera_mm) / 60.0
            photo = sp.shoot_sheet(truth, sheet, c, gain=0.8 * math.pi * d * d / 0.85, supersample=1,
                                   generator=torch.Generator().manual_seed(i))
            photos.append(photo)
            Image.fromarray(np.round(photo * 255).astype(np.uint8)).save(shots / f"{i:02d}.png")
        out = tmp / "out"
        record = capture_set([shots], generator, SetOptions(output=CaptureOptions(output_dir=out), name="set",
                                                            resolution=256, flash_offset_mm=(8.0, 0.0), fov_deg=65.0))
        fitted = _read_maps(out, "set")
        # The network alone on the frontal photo's rectified window (what capture of that crop gives).
        from surfacenet_cli.capture_set import load_marker_set

        photoset, _ = load_marker_set(sorted(shots.glob("*.png")), fov_deg=65.0, flash_offset_mm=(8.0, 0.0),
                                      resolution=256)
        single, frontal = start_maps(generator, photoset)
        from surfacenet_cli.capture_set import _observations

        frontal_obs = _observations(photoset).select([frontal])
        single_t = torch.from_numpy(np.ascontiguousarray(np.moveaxis(
            np.concatenate([single[m] for m in MAP_NAMES], -1), -1, 0)))[None].float()
    truth_small = torch.nn.functional.adaptive_avg_pool2d(truth, (256, 256))
    truth_small[:, 3:6] = torch.nn.functional.normalize(truth_small[:, 3:6], dim=1)
    light = torch.tensor([[-1.2, 1.0, 3.0]])  # up left: no photo's flash
    rows = [("five flash photos of the sheet", [_tile(p[150:750, 300:900]) for p in photos])]
    for label, maps in (("capture-set: fitted", fitted), ("one photo: the network", single_t), ("truth", truth_small)):
        # each material at the gain that best re-renders the frontal photo (its own level)
        gain = fit_gain_srgb(maps, frontal_obs)
        rows.append((label, [*_map_tiles(maps), _relit(maps, light, gain)]))
    label_h = 22
    width = 5 * CELL + 4 * 6
    canvas = Image.new("RGB", (width, len(rows) * (CELL + label_h + 8)), (24, 24, 28))
    draw = ImageDraw.Draw(canvas)
    y = 0
    for label, tiles in rows:
        draw.text((4, y + 4), label + ("" if label.startswith("five") else
                                       ": diffuse, normal, roughness, specular, relit by a new flash"),
                  fill=(230, 230, 230))
        for j, tile in enumerate(tiles):
            canvas.paste(tile, (j * (CELL + 6), y + label_h))
        y += CELL + label_h + 8
    args.output.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(args.output, quality=90)
    fit = record.fit
    print(f"wrote {args.output}: fit rmse {fit['rmse_start']:.4f} -> {fit['rmse']:.4f} in {fit['seconds']:.0f} s")


if __name__ == "__main__":
    main()
