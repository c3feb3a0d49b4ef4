"""Regenerate the golden maps of the shipped model (``tests/golden/``).

Run after shipping a new default model, and only then: the golden test exists so that a change
to capture's pre- or post-processing cannot slip through unnoticed.

    .venv/bin/python scripts/update_golden.py
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "golden"
EXAMPLE = ROOT / "examples" / "photos" / "woven_fabric.png"


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run(
            [sys.executable, "-m", "surfacenet_cli", "capture", str(EXAMPLE), "-o", tmp, "--format", "png16",
             "--quiet", "--threads", "1"],
            check=True,
        )
        for path in sorted(Path(tmp).glob("*.png")):
            shutil.copy(path, GOLDEN / path.name)
            print(GOLDEN / path.name)


if __name__ == "__main__":
    main()
