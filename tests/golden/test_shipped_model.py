"""The shipped default model on an example photo reproduces the committed golden maps.

The golden maps (``tests/golden/woven_fabric_*.png``, 16-bit) were written by
``scripts/update_golden.py`` with the shipped model; any change to reading, pre-processing,
tiling, blending, post-processing or writing that moves a value shows up here. Regenerate them
only together with a new model.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from surfacenet_cli.conventions import MAP_NAMES
from surfacenet_cli.io import read_map
from surfacenet_cli.session import default_model_path

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = Path(__file__).resolve().parent
EXAMPLE = ROOT / "examples" / "photos" / "woven_fabric.png"

# onnxruntime's kernels differ slightly between CPUs (AVX2 vs AVX-512); 16-bit files resolve
# 1.5e-5. A pre/post-processing change (gamma, range, channel order, blending) moves values by
# far more than these bounds.
MAX_ABS = 4e-3
MEAN_ABS = 4e-4


def test_shipped_model_exists_and_is_the_default():
    assert default_model_path().is_file(), f"{default_model_path()} missing: the default model must ship"


def test_shipped_model_matches_golden_maps(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "surfacenet_cli", "capture", str(EXAMPLE), "-o", str(tmp_path),
         "--format", "png16", "--quiet", "--threads", "1"],
        capture_output=True, text=True,
    )
    assert result.returncode == 0, result.stderr
    for name in MAP_NAMES:
        golden = read_map(GOLDEN / f"woven_fabric_{name}.png", name)
        got = read_map(tmp_path / f"woven_fabric_{name}.png", name)
        assert got.shape == golden.shape
        diff = np.abs(got.astype(np.float64) - golden)
        assert diff.max() <= MAX_ABS, f"{name}: max abs diff {diff.max():.2e}"
        assert diff.mean() <= MEAN_ABS, f"{name}: mean abs diff {diff.mean():.2e}"


@pytest.mark.parametrize("name", MAP_NAMES)
def test_golden_maps_are_not_trivial(name):
    # A golden set of constant maps would let a broken model pass.
    golden = read_map(GOLDEN / f"woven_fabric_{name}.png", name)
    assert golden.std(axis=(0, 1)).max() > 1e-3
