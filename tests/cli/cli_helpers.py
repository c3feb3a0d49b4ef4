"""Helpers of the capture CLI tests: photo files written with OpenImageIO, a torch blocker."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenImageIO as oiio


def write_photo(path: Path, pixels: np.ndarray, *, attributes: dict | None = None) -> Path:
    """Write ``(H, W, C)`` uint8/uint16/float32 pixels with OIIO (format from the extension)."""
    h, w, c = pixels.shape
    kind = {np.dtype(np.uint8): "uint8", np.dtype(np.uint16): "uint16", np.dtype(np.float32): "float"}[pixels.dtype]
    spec = oiio.ImageSpec(w, h, c, kind)
    for key, value in (attributes or {}).items():
        spec.attribute(key, value)
    out = oiio.ImageOutput.create(str(path))
    assert out is not None, oiio.geterror()
    assert out.open(str(path), spec), out.geterror()
    assert out.write_image(np.ascontiguousarray(pixels)), out.geterror()
    out.close()
    return path


def random_photo(path: Path, height: int = 40, width: int = 56, seed: int = 0) -> Path:
    """An 8-bit sRGB photo of random pixels."""
    pixels = np.random.default_rng(seed).integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    return write_photo(path, pixels)


# Installed as sitecustomize.py on PYTHONPATH: every `import torch` (or torch.*) fails, attempts
# are recorded, and at exit the interpreter reports (to $NO_TORCH_REPORT) whether torch ended up in
# sys.modules, which surfacenet_cli modules it loaded, and from which file the package came.
TORCH_BLOCKER = '''
import atexit, json, os, sys

class _NoTorch:
    attempts = []

    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            self.attempts.append(name)
            raise ModuleNotFoundError(f"No module named {name!r} (blocked by the test)", name=name)
        return None

_blocker = _NoTorch()
sys.meta_path.insert(0, _blocker)

@atexit.register
def _report():
    loaded = sorted(m for m in sys.modules if m == "torch" or m.startswith("torch."))
    with open(os.environ["NO_TORCH_REPORT"], "w") as f:
        json.dump({"loaded": loaded, "attempts": _blocker.attempts,
                   "surfacenet": sorted(m for m in sys.modules if m.startswith("surfacenet_cli")),
                   "package": getattr(sys.modules.get("surfacenet_cli"), "__file__", None)}, f)
'''
