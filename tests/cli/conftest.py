"""Fixtures of the capture CLI tests: tiny ONNX generators and a subprocess runner."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

# The ONNX and image-file builders live with the capture tests.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "capture"))

from onnx_models import local_generator  # noqa: E402


@pytest.fixture(scope="session")
def model(tmp_path_factory) -> Path:
    """The per-pixel test generator (tile advice 64, overlap 16)."""
    return local_generator(tmp_path_factory.mktemp("model") / "local.onnx")


@pytest.fixture
def run_cli():
    """Run ``python -m surfacenet_cli ARGS`` in a subprocess; returns the CompletedProcess."""

    def run(*args: str, stdin: str | None = None, env: dict | None = None, cwd: Path | None = None):
        full_env = {k: v for k, v in os.environ.items() if k != "SURFACENET_MODEL"}
        full_env.update(env or {})
        return subprocess.run(
            [sys.executable, "-m", "surfacenet_cli", *args],
            input=stdin, capture_output=True, text=True, env=full_env, cwd=cwd, timeout=120,
        )

    return run
