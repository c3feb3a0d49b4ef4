"""The README's showcase: every photo in ``examples/photos`` captured with the shipped model.

    .venv/bin/python scripts/make_showcase.py            # writes docs/images/showcase.jpg

Each row is ``surfacenet render``'s contact sheet of one capture: the photo, the four estimated
maps, then the estimated material relit by a flash and by natural light. Only the repository's own
example photos are used (no third-party data).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

ROOT = Path(__file__).resolve().parents[1]
PHOTOS = ROOT / "examples" / "photos"
TARGET = ROOT / "docs" / "images" / "showcase.jpg"


def _cli(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "surfacenet_cli", *args], check=True)


def main(size: int = 192) -> None:
    from surfacenet_cli import io as sio

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for photo in sorted(PHOTOS.glob("*.png")):
            _cli("capture", str(photo), "-o", tmp, "--quiet", "--threads", "2")
            sheet = Path(tmp) / f"{photo.stem}_sheet.png"
            _cli("render", str(Path(tmp) / photo.stem), "--input", str(photo), "-o", str(sheet),
                 "--size", str(size), "--flash", "1", "--natural", "1")
            rows.append(sio.read_pixels(sheet)[..., :3])  # sRGB-encoded codes / 255
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 4), (0, width - r.shape[1]), (0, 0)), constant_values=1.0) for r in rows]
    sheet = np.concatenate(rows, axis=0)[:-4]
    codes = np.round(np.clip(sheet, 0.0, 1.0) * 255).astype(np.uint8)
    spec = oiio.ImageSpec(codes.shape[1], codes.shape[0], 3, "uint8")
    spec.attribute("Compression", "jpeg:88")
    sio.atomic_write(TARGET, lambda tmp: _write(tmp, codes, spec))
    print(f"{TARGET.relative_to(ROOT)}: {sheet.shape[1]}x{sheet.shape[0]}")


def _write(path: str, codes: np.ndarray, spec) -> None:
    out = oiio.ImageOutput.create("jpg")
    if out is None or not out.open(path, spec) or not out.write_image(codes):
        raise OSError(f"{path}: cannot write JPEG ({oiio.geterror()})")
    out.close()


if __name__ == "__main__":
    main()
