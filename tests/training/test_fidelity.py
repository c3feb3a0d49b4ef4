"""Fidelity fit on a tiny self-made des19-like pair: the renderer's own image with a known light."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
import torch
from click.testing import CliRunner

from surfacenet_cli.training import fidelity as fid

SIZE = 32  # comparison resolution
SIDE = 64  # gt tile side (area-averaged 2x)
LIGHT = (0.25, -0.15, 2.1)
INTENSITY = 18.0


def write_png(path: Path, pixels: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w, _ = pixels.shape
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), oiio.ImageSpec(w, h, 3, "uint8"))
    assert out.write_image(np.ascontiguousarray(pixels))
    out.close()


def smooth_field(rng: np.random.Generator, channels: int) -> np.ndarray:
    coarse = rng.random((channels, 4, 4)).astype(np.float32)
    return torch.nn.functional.interpolate(torch.from_numpy(coarse)[None], size=SIDE, mode="bicubic",
                                           align_corners=False)[0].clamp(0, 1).numpy()


def make_pair(root: Path, name: str = "0_sample", seed: int = 0, ambient: tuple[float, float, float] | None = None,
              rough: tuple[float, float] = (0.25, 0.75), convention: fid.FidelityConvention | None = None) -> None:
    """gt strip of random smooth maps, and an input strip whose first tile is our render of them."""
    rng = np.random.default_rng(seed)
    normal = np.concatenate([(smooth_field(rng, 2) - 0.5) * 0.6, np.ones((1, SIDE, SIDE), np.float32)], 0)
    normal /= np.linalg.norm(normal, axis=0, keepdims=True)
    diffuse = 0.1 + 0.6 * smooth_field(rng, 3)
    rough = np.repeat(rough[0] + (rough[1] - rough[0]) * smooth_field(rng, 1), 3, 0)
    spec = np.repeat(0.04 + 0.1 * smooth_field(rng, 1), 3, 0)
    strip = np.concatenate([(normal + 1) / 2, diffuse, rough, spec], 2)  # (3, SIDE, 4·SIDE) stored values
    codes = np.round(strip.transpose(1, 2, 0) * 255).astype(np.uint8)
    write_png(root / "gt" / f"{name}.png", codes)

    convention = convention or replace(fid.DEFAULT_CONVENTION, size=SIZE)
    svbrdf = fid.decode_gt_strip(torch.from_numpy(codes.astype(np.float32) / 255).permute(2, 0, 1), convention)
    params = torch.tensor([[*LIGHT, math.log(INTENSITY)]])
    if ambient is not None:  # (u, v, E): a distant light along normalize(u, v, 1)
        params = torch.cat([params, torch.tensor([[ambient[0], ambient[1], math.log(ambient[2])]])], 1)
    with torch.no_grad():
        photo = fid._photo(params, svbrdf[None], convention)[0]
    tile = np.round(photo.permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    write_png(root / "input" / f"{name}.png", np.concatenate([tile] + [np.zeros_like(tile)] * 4, 1))


def test_decode_gt_strip_area_average_and_unit_normals():
    strip = torch.rand(3, 8, 32)
    convention = fid.FidelityConvention(size=4, roughness_offset=0.0)
    maps = fid.decode_gt_strip(strip, convention)
    lifted = fid.decode_gt_strip(strip, replace(convention, roughness_offset=0.1))
    torch.testing.assert_close(lifted[6], 0.1 + 0.9 * maps[6])
    assert maps.shape == (10, 4, 4)
    torch.testing.assert_close(maps[0:3, 0, 0], strip[:, 0:2, 8:10].mean((1, 2)))
    torch.testing.assert_close(maps[3:6].norm(dim=0), torch.ones(4, 4))
    with pytest.raises(ValueError, match="4 square tiles"):
        fid.decode_gt_strip(torch.rand(3, 8, 24), convention)


def test_fit_recovers_a_known_light(tmp_path: Path):
    convention = replace(fid.DEFAULT_CONVENTION, size=SIZE, ambient=False)
    make_pair(tmp_path, convention=convention)
    report = fid.run_fidelity(tmp_path, convention=convention, iterations=60)
    (fit,) = report.fits
    assert fit.rmse < 0.01
    assert np.allclose(fit.light[:2], LIGHT[:2], atol=0.08), fit
    assert fit.light[2] == pytest.approx(LIGHT[2], rel=0.15)
    assert fit.intensity == pytest.approx(INTENSITY, rel=0.25)
    assert report.mean_rmse == pytest.approx(fit.rmse)
    spread = fid.spread_from_fits(report.fits, report.convention)
    assert spread["x"]["mean"] == pytest.approx(fit.light[0]) and spread["x"]["std"] == 0.0


def test_fit_recovers_flash_and_ambient_light(tmp_path: Path):
    # A shiny material, so that the distant light's highlight (at 2.75·(u, v)) shows.
    convention = replace(fid.DEFAULT_CONVENTION, size=SIZE, ambient=True)
    make_pair(tmp_path, ambient=(0.2, -0.15, 1.5), rough=(0.15, 0.3), convention=convention)
    report = fid.run_fidelity(tmp_path, convention=convention, iterations=60)
    (fit,) = report.fits
    # Two lights at 32² leave some flash height/intensity/position trade-off: looser than above.
    assert fit.rmse < 0.02
    assert np.allclose(fit.light[:2], LIGHT[:2], atol=0.12), fit
    dx, dy, dz, e = fit.ambient
    assert np.allclose([dx / dz, dy / dz], [0.2, -0.15], atol=0.05), fit
    assert e == pytest.approx(1.5, rel=0.35)
    spread = fid.spread_from_fits(report.fits, report.convention)
    assert fid.flash_spread(spread, report.convention).ambient_probability == 1.0


def test_missing_layout_is_a_dataset_error(tmp_path: Path):
    from surfacenet_cli.errors import DatasetError

    with pytest.raises(DatasetError, match="input/ and gt/"):
        fid.find_pairs(tmp_path)
    (tmp_path / "input").mkdir()
    (tmp_path / "gt").mkdir()
    with pytest.raises(DatasetError, match="no input"):
        fid.find_pairs(tmp_path)


def test_cli_prints_mean_on_last_line(tmp_path: Path):
    from surfacenet_cli.cli import main

    make_pair(tmp_path / "des19", "0_a", seed=1)
    result = CliRunner().invoke(main, ["fidelity", "--data", str(tmp_path / "des19"), "--size", str(SIZE),
                                       "--iterations", "20", "--json", str(tmp_path / "fit.json")])
    assert result.exit_code == 0, result.output
    lines = result.output.strip().splitlines()
    assert lines[0].startswith("0_a") and "rmse" in lines[0]
    assert lines[-1].startswith("mean RMSE over 1 images:")
    assert (tmp_path / "fit.json").is_file()
    bad = CliRunner().invoke(main, ["fidelity", "--data", str(tmp_path / "nothing")])
    assert bad.exit_code != 0 and "input/ and gt/" in bad.output
