"""Make the example photos in ``examples/photos/``: procedural materials under a phone flash.

Every example is made here from the project's own procedural generator and renderer (never from
``../shared`` data), so the repository may ship them. Run: ``python scripts/make_examples.py``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from surfacenet_cli.io import write_map
from surfacenet_cli.rendering.photo import srgb_to_linear, to_photo
from surfacenet_cli.rendering.render import render
from surfacenet_cli.rendering.scenes import flash_scene
from surfacenet_cli.training.procedural import generate_material, to_svbrdf_tensor

#: name -> (family, seed, size, (height, width) crop, exposure)
EXAMPLES = {
    "painted_planks": ("planks", 11, 512, (512, 512), 1.0),
    "red_bricks": ("bricks", 7, 768, (512, 768), 1.0),
    "brushed_metal": ("brushed_metal", 3, 384, (384, 384), 0.25),
    "woven_fabric": ("fabric", 5, 320, (320, 320), 1.0),
}


def make(name: str, family: str, seed: int, size: int, crop: tuple[int, int], exposure: float, out: Path) -> Path:
    material = generate_material(seed, size, family)
    h, w = crop
    top, left = (size - h) // 2, (size - w) // 2
    # The renderer's patch spans [-1, 1]²: a non-square example renders the square material and
    # crops the photo, so pixels stay square and the flash stays centred.
    radiance = render(to_svbrdf_tensor(material)[None], flash_scene(1))
    g = torch.Generator().manual_seed(seed)
    photo = to_photo(radiance, exposure=exposure, noise_std=0.01, generator=g)
    photo = photo[..., top : top + h, left : left + w]
    path = out / f"{name}.png"
    # write_map's diffuse encoding is sRGB 8-bit: exactly a photo file.
    write_map(path, "diffuse", np.ascontiguousarray(srgb_to_linear(photo)[0].permute(1, 2, 0).numpy()),
              fmt="png", metadata={"surfacenet:example": f"procedural {family} seed {seed}"})
    return path


def main() -> None:
    out = Path(__file__).resolve().parents[1] / "examples" / "photos"
    out.mkdir(parents=True, exist_ok=True)
    for name, (family, seed, size, crop, exposure) in EXAMPLES.items():
        print(make(name, family, seed, size, crop, exposure, out))


if __name__ == "__main__":
    main()
