"""``surfacenet capture --level-tiles``: off by default for models that do not advise it (same bytes),
on by the model's advice, recorded in the maps' metadata, and overridable both ways."""

from __future__ import annotations

from pathlib import Path

from cli_helpers import random_photo
from click.testing import CliRunner
from onnx_models import contract_json, tile_mean_generator

from surfacenet_cli.cli import main
from surfacenet_cli.conventions import MAP_NAMES
from surfacenet_cli.io import read_metadata


def capture(tmp_path: Path, model: Path, out: str, *flags: str):
    result = CliRunner().invoke(main, ["capture", str(tmp_path / "p.png"), "--model", str(model), "-o",
                                       str(tmp_path / out), "--tile", "32", "--overlap", "8", "-q", *flags])
    assert result.exit_code == 0, result.output
    return {name: (tmp_path / out / f"p_{name}.png").read_bytes() for name in MAP_NAMES}


def test_levelling_follows_the_advice_and_the_flags(tmp_path):
    random_photo(tmp_path / "p.png", 70, 90)
    plain = tile_mean_generator(tmp_path / "plain.onnx")
    advised = tile_mean_generator(tmp_path / "advised.onnx", metadata=contract_json(map_range=(0.0, 1.0), level=True))
    default = capture(tmp_path, plain, "a")
    assert capture(tmp_path, plain, "b", "--no-level-tiles") == default
    assert "surfacenet:level_tiles" not in read_metadata(tmp_path / "a" / "p_roughness.png")
    on = capture(tmp_path, plain, "c", "--level-tiles")
    assert on["roughness"] != default["roughness"]
    assert read_metadata(tmp_path / "c" / "p_roughness.png")["surfacenet:level_tiles"]
    assert capture(tmp_path, advised, "d") == capture(tmp_path, advised, "e", "--level-tiles")
    assert capture(tmp_path, advised, "f", "--no-level-tiles") != capture(tmp_path, advised, "g")
