"""`surfacenet capture` runs with PyTorch made unimportable and never loads it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from cli_helpers import TORCH_BLOCKER, random_photo


def test_capture_without_torch(tmp_path, model):
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(TORCH_BLOCKER)
    report = tmp_path / "report.json"
    photo = random_photo(tmp_path / "p.png")
    env = {k: v for k, v in os.environ.items() if k not in ("SURFACENET_MODEL", "PYTHONPATH")}
    env.update(PYTHONPATH=str(site), NO_TORCH_REPORT=str(report))

    check = subprocess.run([sys.executable, "-c", "import torch"], env=env, capture_output=True, text=True)
    assert check.returncode != 0 and "blocked by the test" in check.stderr  # the blocker works

    proc = subprocess.run(
        [sys.executable, "-m", "surfacenet_cli", "capture", str(photo), "--model", str(model),
         "-o", str(tmp_path / "out"), "--json"],
        env=env, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["status"] == "ok"
    assert len(list(Path(tmp_path / "out").iterdir())) == 4
    result = json.loads(report.read_text())
    assert result["loaded"] == []
    assert "surfacenet_cli.capture" in result["surfacenet"] and "surfacenet_cli.tiling" in result["surfacenet"]
    assert not any(m.startswith("surfacenet_cli.training") for m in result["surfacenet"])
