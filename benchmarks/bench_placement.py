"""Tile placement (scenes.TilePlacement): render cost, metering error, brightness of far tiles.

    python benchmarks/bench_placement.py timing     [--batches 10]
    python benchmarks/bench_placement.py metering   [--root ../shared/data/pbr] [--materials 8]
    python benchmarks/bench_placement.py brightness [--root ../shared/data/pbr] [--materials 8]

All on ONE thread (``torch.set_num_threads(1)``), times in CPU seconds of this process.

* ``timing``: ``render_inputs`` per batch of 6 flash photos at 128² and 192², without and with
  the default placement (same seeds, so the same flashes).
* ``metering``: the highlight-protection gain of a tiled photo metered the fast way
  (``datasets.metered_highlight_gain``: 1 / stride² of the crop's pixels, shuffled, rendered
  under the photo's scene), or with the crop stretched once over the photo, against metering a
  full-resolution render of the whole photo (the 192² crop's maps tiled k × k), for k in
  {2, 4, 8}, on real materials and drawn camera settings (point flashes); prints the error of
  ``ln gain``, also for the reference with the tiling shifted by half a crop (how much the gain
  depends on what lies under the flash) and for metering the tile alone.
* ``brightness``: mean of corner tiles over centre tiles of one photo (k = 10: tiles at offsets
  (±9, ±9) and (0, 0)), of the 8-bit photo (metered gain, no noise or JPEG) decoded to linear
  and as encoded, at a field of view of 40° and 70°.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from surfacenet_cli.rendering import render as R  # noqa: E402
from surfacenet_cli.training import datasets  # noqa: E402
from surfacenet_cli.training.materials import load_materials  # noqa: E402

_SHOWN = ("Metal", "Wood", "tile", "gold", "marble", "Plaster", "Paper", "steel", "rock", "leather", "tiles", "brick")


def crops(root: str, count: int, size: int, seed: int = 0) -> torch.Tensor:
    """``(count, 10, size, size)`` crops of real materials (a spread of shiny and matte ones)."""
    paths = sorted(os.listdir(root))
    matched = [p for p in paths if any(s.lower() in p.lower() for s in _SHOWN)]
    picked = [matched[i] for i in np.linspace(0, len(matched) - 1, min(count, len(matched))).round().astype(int)]
    mats, _ = load_materials([os.path.join(root, p) for p in picked], max_size=512, on_skip=lambda m: None)
    rng = np.random.default_rng(seed)
    out = []
    for m in mats:
        x = torch.from_numpy(m.stacked()).permute(2, 0, 1)
        top = int(rng.integers(0, x.shape[1] - size + 1))
        left = int(rng.integers(0, x.shape[2] - size + 1))
        out.append(x[:, top:top + size, left:left + size])
    print(f"materials: {', '.join(m.name for m in mats)}")
    return torch.stack(out)


def timing(args: argparse.Namespace) -> None:
    g = torch.Generator().manual_seed(0)
    for size in (128, 192):
        n = torch.cat([torch.rand(6, 2, size, size, generator=g) * 1.2 - 0.6, torch.ones(6, 1, size, size)], 1)
        maps = torch.cat([torch.rand(6, 3, size, size, generator=g), n / n.norm(dim=1, keepdim=True),
                          torch.rand(6, 1, size, size, generator=g), torch.rand(6, 3, size, size, generator=g)], 1)
        for placement in (None, R.TilePlacement()):
            datasets.render_inputs(maps, generator=torch.Generator().manual_seed(99), placement=placement)
            start = time.process_time()
            for seed in range(args.batches):
                datasets.render_inputs(maps, generator=torch.Generator().manual_seed(seed), placement=placement)
            ms = (time.process_time() - start) / args.batches * 1e3
            print(f"{size}²  placement={'default' if placement else 'None':7s}  {ms:7.1f} ms per batch of 6")


def stretched_gain(maps: torch.Tensor, scenes: R.TileScenes, params: R.PhotoParams, stride: int) -> torch.Tensor:
    """The alternative to shuffling: the crop stretched once over the photo, every stride-th pixel."""
    sub = maps[..., stride // 2::stride, stride // 2::stride]
    return R.highlight_gain(R.render(sub, scenes.photo), params.clip_budget, exposure=params.exposure,
                            white_balance=params.white_balance)


def metering(args: argparse.Namespace) -> None:
    crop = 192
    maps = crops(args.root, args.materials, crop)
    b = maps.shape[0]
    spread = replace(R.DEFAULT_FLASH_SPREAD, disc_probability=0.0)  # a point flash: the reference stays affordable
    rows = []
    for k in (2, 4, 8):
        for draw in range(args.draws):
            g = torch.Generator().manual_seed(1000 * k + draw)
            scenes = R.sample_tile_scenes(b, generator=g, spread=spread,
                                          placement=R.TilePlacement(centre_probability=0.0, scale_range=(k, k)))
            params = R.sample_photo_params(b, generator=g)
            ref = torch.cat([R.highlight_gain(R.render(maps[i:i + 1].repeat(1, 1, k, k), scenes.photo.select([i])),
                                              params.clip_budget[i], exposure=params.exposure[i],
                                              white_balance=params.white_balance[i]) for i in range(b)])
            radiance = R.render(maps, scenes.tile)
            # The same photo with the tiled material shifted by half a crop: how much the gain
            # depends on which part of the material lies under the flash.
            shifted = maps.roll((crop // 2, crop // 3), (2, 3))
            ref2 = torch.cat([R.highlight_gain(R.render(shifted[i:i + 1].repeat(1, 1, k, k), scenes.photo.select([i])),
                                               params.clip_budget[i], exposure=params.exposure[i],
                                               white_balance=params.white_balance[i]) for i in range(b)])
            row = [k, ref]
            for stride in (1, 4):
                row.append(stretched_gain(maps, scenes, params, stride))
            for stride in (2, 4):
                row.append(datasets.metered_highlight_gain(maps, scenes, radiance, params, stride=stride))
            row.append(ref2)
            # Metering the tile itself (what to_photo's own clip budget would do).
            row.append(R.highlight_gain(radiance, params.clip_budget, exposure=params.exposure,
                                        white_balance=params.white_balance))
            rows.append(row)
    for k in (2, 4, 8):
        ref = torch.cat([r[1] for r in rows if r[0] == k])
        floor = 1 / R.MAX_HIGHLIGHT_DARKENING
        print(f"k = {k}: of {ref.numel()} photos the reference darkens {int((ref < 1).sum())}, "
              f"{int((ref <= floor + 1e-6).sum())} of them to the floor; errors over the photos where "
              "the reference or the estimate is strictly between the floor and 1:")
        for col, name in ((2, "stretched, stride 1"), (3, "stretched, stride 4"), (4, "shuffled, stride 2"),
                          (5, "shuffled, stride 4"), (6, "shifted reference"), (7, "the tile itself")):
            est = torch.cat([r[col] for r in rows if r[0] == k])
            inside = ((ref > floor + 1e-6) & (ref < 1)) | ((est > floor + 1e-6) & (est < 1))
            err = (est.log() - ref.log()).abs()[inside]
            print(f"   {name:20s}  |ln gain error|: median {float(err.median()):.3f}, "
                  f"90 % {float(err.quantile(0.9)):.3f}, max {float(err.max()):.3f};  "
                  f"mean signed {float((est.log() - ref.log())[inside].mean()):+.3f}  (n = {int(inside.sum())})")


def brightness(args: argparse.Namespace) -> None:
    crop, k = 192, 10.0
    maps = crops(args.root, args.materials, crop)
    b = maps.shape[0]
    offsets = [(0.0, 0.0), (9.0, 9.0), (-9.0, 9.0), (9.0, -9.0), (-9.0, -9.0)]
    for fov in (40.0, 70.0):
        lin, srgb = {"centre": [], "corner": []}, {"centre": [], "corner": []}
        for draw in range(args.draws):
            g = torch.Generator().manual_seed(draw)
            placement = R.TilePlacement(centre_probability=0.0, scale_range=(k, k), fov_range_deg=(fov, fov))
            base = R.sample_tile_scenes(b, generator=g, placement=placement)
            params = R.sample_photo_params(b, generator=g)
            params = replace(params, noise_std=torch.zeros(b), jpeg_quality=torch.zeros(b, dtype=torch.long))
            for off in offsets:
                o = torch.tensor(off).expand(b, 2)
                scenes = R.TileScenes(tile=R.place_scene(base.photo, base.scale, o), photo=base.photo,
                                      scale=base.scale, offset=o)
                radiance = R.render(maps, scenes.tile)
                gain = datasets.metered_highlight_gain(maps, scenes, radiance, params)
                photo = R.to_photo(radiance, exposure=params.exposure * gain, white_balance=params.white_balance)
                key = "centre" if off == (0.0, 0.0) else "corner"
                lin[key].append(R.srgb_to_linear(photo).mean())
                srgb[key].append(photo.mean())
        ratio_lin = float(torch.stack(lin["corner"]).mean() / torch.stack(lin["centre"]).mean())
        ratio_srgb = float(torch.stack(srgb["corner"]).mean() / torch.stack(srgb["centre"]).mean())
        print(f"fov {fov:.0f}°, k = {k:.0f}: corner / centre tile mean of the photo: linear {ratio_lin:.3f}, "
              f"sRGB-encoded {ratio_srgb:.3f}  (photo means: centre {float(torch.stack(srgb['centre']).mean()):.3f}, "
              f"corner {float(torch.stack(srgb['corner']).mean()):.3f})")
        # The flash alone, flat white Lambertian, mean height ratio: the geometric falloff.
        d = 1 / math.tan(math.radians(fov) / 2)
        h = d * R.DEFAULT_FLASH_SPREAD.height_ratio_mean
        r2 = 2 * (0.9 ** 2)
        print(f"   point flash at the mean height ratio, flat Lambertian: corner / centre irradiance "
              f"{(h * h / (h * h + r2)) ** 1.5:.3f}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=("timing", "metering", "brightness"))
    parser.add_argument("--root", default="../shared/data/pbr")
    parser.add_argument("--materials", type=int, default=8)
    parser.add_argument("--draws", type=int, default=3)
    parser.add_argument("--batches", type=int, default=10)
    args = parser.parse_args()
    torch.set_num_threads(1)
    with torch.no_grad():
        {"timing": timing, "metering": metering, "brightness": brightness}[args.what](args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
