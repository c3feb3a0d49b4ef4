"""scripts/build_pool.py's per-material conversion on synthetic candidates (no package needed)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from surfacenet_cli.training import pool

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "build_pool.py"


@pytest.fixture(scope="module")
def build_pool():
    spec = importlib.util.spec_from_file_location("build_pool", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["build_pool"] = module  # dataclasses look their module up while the class is made
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop("build_pool", None)


def _bumps(size: int = 64) -> np.ndarray:
    """OpenGL normals (+Y up) of a tileable height field, stored as (n + 1) / 2."""
    row, col = np.mgrid[0:size, 0:size].astype(np.float64)
    arg1, arg2 = 2 * np.pi * (2 * col + row) / size, 2 * np.pi * (col - 3 * row) / size
    dx = np.cos(arg1) * 2 * np.pi * 2 / size * 3 + np.cos(arg2) * 2 * np.pi / size * 2
    drow = np.cos(arg1) * 2 * np.pi / size * 3 - np.cos(arg2) * 2 * np.pi * 3 / size * 2
    n = np.stack([-dx, drow, np.ones_like(dx)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return ((n + 1) / 2).astype(np.float32)


def _candidate(build_pool, files: dict[str, np.ndarray], roughness: str):
    return build_pool.Candidate(id="test__thing", family="test", package="test-data",
                                files={role: role for role in files}, licence="CC0-1.0",
                                read=lambda role: files[role], roughness=roughness)


def test_a_directx_map_in_an_opengl_family_is_flipped_by_its_integrability(build_pool):
    gl = _bumps()
    colour = np.full((64, 64, 3), 0.5, dtype=np.float32)
    candidate = _candidate(build_pool, {"basecolor": colour, "normal": pool.flip_green(gl)}, "constant:32")
    material, info = build_pool.convert(candidate, family_flip=False)
    expected = pool.decode_normal(gl)
    assert (material.normal * expected).sum(axis=-1).min() > 0.999
    assert info["checks"]["green_sign_from"] == "integrability"
    assert info["checks"]["integrability_ratio_as_stored"] < 0.8 < info["checks"]["integrability_ratio"]
    assert any("green flipped for this material" in c for c in info["conversions"])
    # The constant roughness of a Blinn-Phong exponent of 32.
    np.testing.assert_allclose(material.roughness, (2 / 34) ** 0.25, rtol=1e-6)
    assert material.metallic is None


def test_the_family_flip_is_applied_and_a_consistent_map_keeps_it(build_pool):
    gl = _bumps()
    colour = np.full((64, 64, 3), 0.5, dtype=np.float32)
    candidate = _candidate(build_pool, {"basecolor": colour, "normal": pool.flip_green(gl)}, "constant:15")
    material, info = build_pool.convert(candidate, family_flip=True)
    assert (material.normal * pool.decode_normal(gl)).sum(axis=-1).min() > 0.999
    assert sum("green flipped" in c for c in info["conversions"]) == 1


def test_stk_gloss_layer_gives_roughness_and_metallic(build_pool):
    gloss = np.zeros((64, 64, 3), dtype=np.float32)
    gloss[..., 0] = 0.5  # R: gloss -> exponent 2^6 = 64
    gloss[:32, :, 1] = 1.0  # G: metalness in the top half
    colour = np.full((128, 128, 3), 0.8, dtype=np.float32)  # twice the size: brought to 64
    candidate = _candidate(build_pool, {"basecolor": colour, "normal": _bumps(), "gloss": gloss}, "stk-gloss")
    material, info = build_pool.convert(candidate, family_flip=False)
    assert material.basecolor.shape == (64, 64, 3)
    np.testing.assert_allclose(material.roughness, (2 / 66) ** 0.25, rtol=1e-5)
    np.testing.assert_allclose(material.metallic[:32], 1.0)
    np.testing.assert_allclose(material.metallic[32:], 0.0)
    assert info["roughness_source"].startswith("per-pixel")


def test_cut_out_colour_maps_are_refused(build_pool):
    colour = np.ones((64, 64, 4), dtype=np.float32)
    colour[:16, :, 3] = 0.0  # a quarter transparent
    candidate = _candidate(build_pool, {"basecolor": colour, "normal": _bumps()}, "constant:32")
    with pytest.raises(ValueError, match="cut-out"):
        build_pool.convert(candidate, family_flip=False)
    candidate.alpha_is_opacity = False  # 0 A.D.'s player-colour mask: alpha is not opacity
    material, _ = build_pool.convert(candidate, family_flip=False)
    np.testing.assert_allclose(material.basecolor, 1.0, atol=1e-6)
