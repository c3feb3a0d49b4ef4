"""The README's screenshot of ``surfacenet view``: an example photo's page in headless Chromium.

    .venv/bin/python scripts/view_screenshot.py          # writes docs/images/view.jpg

Captures ``examples/photos/painted_planks.png`` with the shipped model (``--workflow metal-rough
--material gltf``), writes its page with ``surfacenet view --input`` (so the photo shows beside
its render), opens it from disk in headless Chromium (``make chromium``; the driver is
``tests/cli/headless_chromium.py``) and takes the whole page in its default view (studio light,
the flashlight over the upper left), at 1100 CSS pixels wide.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "cli"))

from headless_chromium import chromium, open_page  # noqa: E402

PHOTO = ROOT / "examples" / "photos" / "painted_planks.png"
TARGET = ROOT / "docs" / "images" / "view.jpg"


def _cli(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "surfacenet_cli", *args], check=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photo", type=Path, default=PHOTO)
    parser.add_argument("-o", "--output", type=Path, default=TARGET)
    parser.add_argument("--width", type=int, default=1100)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        _cli("capture", str(args.photo), "-o", str(out), "--workflow", "metal-rough", "--material", "gltf", "--quiet")
        _cli("view", str(out / args.photo.stem), "--input", str(args.photo))
        with chromium() as browser:
            page = open_page(browser, out / f"{args.photo.stem}.view.html", width=args.width, height=800)
            page.evaluate("surfacenetView.ready")
            page.evaluate("surfacenetView.set({light: [-0.18, 0.16]})", timeout=240)
            errors = page.errors()
            if errors:
                raise SystemExit(f"the page logged errors: {errors}")
            args.output.write_bytes(page.screenshot(full_page=True, fmt="jpeg", quality=85))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
