"""Finding and running Blender for the tests that load our glTF files into it.

bpy (Blender as a Python module) pins numpy < 2 and is about 1 GB, so it never goes into the
project's environment: it lives in ``.venv-blender`` (``make blender-venv``). The tests use, in
this order: ``$SURFACENET_BLENDER`` (a Python with bpy, or a ``blender`` program), the repository's
``.venv-blender/bin/python``, a ``blender`` program on PATH.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "blender_check.py"
BLENDER_ENV = "SURFACENET_BLENDER"


def find_blender() -> str | None:
    """The Blender to use (a Python with bpy or a blender program), or None."""
    candidates = [os.environ.get(BLENDER_ENV), str(ROOT / ".venv-blender" / "bin" / "python"), shutil.which("blender")]
    return next((c for c in candidates if c and os.access(c, os.X_OK)), None)


def require_blender() -> str:
    found = find_blender()
    if found is None:
        pytest.skip(f"Blender is not installed: `make blender-venv` (pip install bpy into .venv-blender), "
                    f"apt-get install blender, or set ${BLENDER_ENV}")
    return found


def run_blender_check(blender: str, gltf: Path, *args: str, timeout: float = 300) -> tuple[int, dict, str]:
    """Run scripts/blender_check.py on ``gltf``: (exit status, its JSON report, stderr)."""
    if Path(blender).name.startswith("blender"):
        command = [blender, "--background", "--factory-startup", "--python", str(SCRIPT), "--", str(gltf), *args]
    else:
        command = [blender, str(SCRIPT), str(gltf), *args]
    done = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
    # The report is the last JSON object on stdout (Blender prints its own lines before it).
    start = done.stdout.rfind("\n{")
    text = done.stdout[start + 1:] if start >= 0 else done.stdout
    try:
        report = json.loads(text)
    except ValueError:
        raise AssertionError(f"no report from {command}:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}") from None
    return done.returncode, report, done.stderr
