"""The material pool's figures for docs/material-pool.md (needs the built pool and torch).

- ``docs/images/pool-sample.jpg``: a contact sheet of a sample of the pool, each material as its
  base colour beside its normal map, families in turn;
- ``docs/images/pool-checks.jpg``: per family, a few materials (centre half of each map): the
  source's own colour texture as stored, the converted normal and roughness, our renderer's flash
  render of the converted material (camera and flash above the top-left quadrant) and the same
  with the green channel flipped (what a wrong convention gives), then the normals lit from the
  top of the image (Lambert), as converted and flipped.

Usage::

    python scripts/pool_figures.py                 # data/pool + configs/pool-manifest.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from surfacenet_cli.conventions import MAP_NAMES  # noqa: E402
from surfacenet_cli.training.materials import load_material, read_pixels  # noqa: E402
from surfacenet_cli.training.preview import map_tiles, relit_tiles  # noqa: E402


def _tile(values: np.ndarray, size: int) -> np.ndarray:
    """Centre square of ``(H, W, C)`` resampled to ``size`` (nearest, for speed); 3 channels."""
    h, w = values.shape[:2]
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    idx = (np.arange(size) * side / size).astype(int)
    out = values[top + idx][:, left + idx]
    return np.repeat(out, 3, axis=-1) if out.shape[-1] == 1 else out[..., :3]


#: Name parts of materials whose relief is regular and large (picked for the checks figure).
STRUCTURED = ("brick", "tile", "plank", "panel", "roof", "paving", "cobble", "stone", "wall", "floor", "corrug")


def _centre_half(values: np.ndarray) -> np.ndarray:
    h, w = values.shape[:2]
    return values[h // 4: h // 4 + h // 2, w // 4: w // 4 + w // 2]


#: Direction of the light of :func:`top_lit`: from the top of the image (+Y, OpenGL), 45° up.
TOP_LIGHT = np.array([0.0, 1.0, 1.0], dtype=np.float32) / np.sqrt(2.0)


def top_lit(normal: np.ndarray) -> np.ndarray:
    """Lambert shading ``max(n . l, 0)`` under :data:`TOP_LIGHT`, ``(H, W, 3)`` grey: with the
    right green sign, the upper edges of raised shapes (bricks, stones, tiles) are the bright ones."""
    shade = np.clip(np.asarray(normal, dtype=np.float32) @ TOP_LIGHT, 0.0, 1.0)
    return np.repeat(shade[..., None], 3, axis=-1)


def _write_jpeg(path: Path, srgb: np.ndarray, quality: int = 88) -> None:
    import OpenImageIO as oiio

    pixels = np.clip(np.round(srgb * 255), 0, 255).astype(np.uint8)
    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], 3, oiio.UINT8)
    spec.attribute("Compression", f"jpeg:{quality}")
    out = oiio.ImageOutput.create(str(path))
    if out is None or not out.open(str(path), spec):
        raise OSError(f"{path}: cannot write ({oiio.geterror()})")
    out.write_image(pixels)
    out.close()


def sample_sheet(entries: list[dict], pool_root: Path, columns: int, rows: int, size: int) -> np.ndarray:
    """``rows`` x ``columns`` cells of [base colour | normal], families interleaved."""
    by_family: dict[str, list[dict]] = {}
    for e in entries:
        by_family.setdefault(e["family"], []).append(e)
    rng = np.random.default_rng(0)
    queues = {f: list(rng.permutation(len(v))) for f, v in by_family.items()}
    picks: list[dict] = []
    while len(picks) < columns * rows and any(queues.values()):
        for family, queue in queues.items():
            if queue and len(picks) < columns * rows:
                picks.append(by_family[family][queue.pop(0)])
    cells = []
    for e in picks:
        base = read_pixels(pool_root / e["folder"] / "basecolor.png")  # sRGB, as stored
        normal = read_pixels(pool_root / e["folder"] / "normal.png")  # (n + 1) / 2
        cells.append(np.concatenate([_tile(base, size), _tile(normal, size)], axis=1))
    blank = np.ones((size, 2 * size, 3), dtype=np.float32)
    cells += [blank] * (columns * rows - len(cells))
    grid = [np.concatenate(cells[r * columns:(r + 1) * columns], axis=1) for r in range(rows)]
    return np.concatenate(grid, axis=0)


def checks_sheet(entries: list[dict], pool_root: Path, sources: dict[str, Path], per_family: int, size: int,
                 ) -> tuple[np.ndarray, list[str]]:
    """Per family ``per_family`` rows: [source colour | normal | roughness | flash | flash, green flipped]."""
    rows, names = [], []
    by_family: dict[str, list[dict]] = {}
    for e in entries:
        by_family.setdefault(e["family"], []).append(e)
    for group in by_family.values():
        # Materials with large, regular relief (bricks, tiles, planks...) show a wrong sign best.
        def structured(e: dict) -> tuple[bool, float]:
            return (not any(w in e["id"] for w in STRUCTURED), e["checks"]["mean_z"])

        for e in sorted(group, key=structured)[:per_family]:
            m = load_material(pool_root / e["folder"])
            # The centre half of the map, so that the relief is large enough to see.
            maps = {k: _tile(_centre_half(v), size)[..., : v.shape[-1]] for k, v in m.maps.items()}
            maps["normal"] = maps["normal"] / np.linalg.norm(maps["normal"], axis=-1, keepdims=True)
            flipped = dict(maps, normal=maps["normal"] * np.array([1.0, -1.0, 1.0], dtype=np.float32))
            source_colour = _source_colour(e, sources, size)
            tiles = dict(zip(MAP_NAMES, map_tiles(maps), strict=True))
            # The paper's second evaluation view: camera and flash above the top-left quadrant, so
            # that the relief is lit from one side (the centre view lights it head-on).
            row = [source_colour, tiles["normal"], tiles["roughness"], relit_tiles(maps, flash=2, natural=0)[1],
                   relit_tiles(flipped, flash=2, natural=0)[1], top_lit(maps["normal"]), top_lit(flipped["normal"])]
            rows.append(np.concatenate([np.clip(t, 0, 1) for t in row], axis=1))
            names.append(e["id"])
    return np.concatenate(rows, axis=0), names


def _source_colour(entry: dict, sources: dict[str, Path], size: int) -> np.ndarray:
    """The source's own colour texture as stored (sRGB), read from the installed package."""
    from surfacenet_cli.io import read_pixels as read_all_channels

    family, file = entry["family"], entry["original_files"]["basecolor"]
    try:
        if family.startswith("0ad"):
            import tempfile
            import zipfile

            with zipfile.ZipFile(sources["0ad"]) as z, tempfile.TemporaryDirectory() as tmp:
                target = Path(tmp) / Path(file).name
                target.write_bytes(z.read(file))
                pixels = read_all_channels(target)
        else:
            pixels = read_all_channels(sources[family] / file)
    except Exception:  # noqa: BLE001 - a missing package only blanks the tile
        return np.full((size, size, 3), 0.5, dtype=np.float32)
    pixels = np.asarray(pixels, dtype=np.float32)
    pixels = pixels[..., None] if pixels.ndim == 2 else pixels
    return _tile(_centre_half(pixels[..., :3] if pixels.shape[-1] >= 3 else pixels[..., :1]), size)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pool", type=Path, default=REPO / "data/pool")
    parser.add_argument("--manifest", type=Path, default=REPO / "configs/pool-manifest.json")
    parser.add_argument("--root", type=Path, default=Path("/"), help="where the packages are installed")
    parser.add_argument("--sample", type=Path, default=REPO / "docs/images/pool-sample.jpg")
    parser.add_argument("--checks", type=Path, default=REPO / "docs/images/pool-checks.jpg")
    args = parser.parse_args(argv)
    entries = json.loads(args.manifest.read_text())["materials"]
    sources = {"redeclipse": args.root / "usr/share/games/redeclipse/data",
               "supertuxkart": args.root / "usr/share/games/supertuxkart/data",
               "0ad": args.root / "usr/share/games/0ad/mods/public/public.zip"}
    _write_jpeg(args.sample, sample_sheet(entries, args.pool, columns=8, rows=6, size=96))
    sheet, names = checks_sheet(entries, args.pool, sources, per_family=2, size=160)
    _write_jpeg(args.checks, sheet)
    print(f"wrote {args.sample} and {args.checks} (rows: {', '.join(names)})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

