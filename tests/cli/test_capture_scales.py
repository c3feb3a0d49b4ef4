"""``surfacenet capture --scales``: the default is today's single pass, byte for byte; records and errors."""

from __future__ import annotations

import json

from cli_helpers import random_photo
from click.testing import CliRunner

from surfacenet_cli.capture import pass_grids
from surfacenet_cli.cli import main
from surfacenet_cli.conventions import MAP_NAMES
from surfacenet_cli.io import read_map, read_metadata
from surfacenet_cli.session import load_generator


def invoke(*args: str):
    return CliRunner().invoke(main, ["capture", *args])


def test_scales_1_writes_the_same_bytes_as_no_flag(tmp_path, model):
    photo = random_photo(tmp_path / "p.png", 70, 90)
    plain = invoke(str(photo), "--model", str(model), "-o", str(tmp_path / "a"), "--tile", "32", "--overlap", "8",
                   "--json")
    ones = invoke(str(photo), "--model", str(model), "-o", str(tmp_path / "b"), "--tile", "32", "--overlap", "8",
                  "--json", "--scales", "1")
    assert plain.exit_code == 0 and ones.exit_code == 0, plain.stderr + ones.stderr
    for name in MAP_NAMES:
        assert (tmp_path / "a" / f"p_{name}.png").read_bytes() == (tmp_path / "b" / f"p_{name}.png").read_bytes()
    assert json.loads(ones.stdout)["scales"] == [1] == json.loads(plain.stdout)["scales"]


def test_multiscale_run_records_its_scales_and_tiles_and_keeps_the_other_maps(tmp_path, model):
    photo = random_photo(tmp_path / "p.png", 70, 90)
    single = invoke(str(photo), "--model", str(model), "-o", str(tmp_path / "a"), "--tile", "32", "--overlap", "8")
    multi = invoke(str(photo), "--model", str(model), "-o", str(tmp_path / "b"), "--tile", "32", "--overlap", "8",
                   "--json", "--scales", "4,1,2")
    assert single.exit_code == 0 and multi.exit_code == 0, single.stderr + multi.stderr
    record = json.loads(multi.stdout)
    grids = pass_grids(load_generator(model), 70, 90, scales=(1, 2, 4), tile=32, overlap=8)
    assert record["scales"] == [1, 2, 4] and record["tiles"] == sum(g.count for g in grids) > grids[0].count
    assert read_metadata(tmp_path / "b" / "p_normal.png")["surfacenet:scales"] == "1,2,4"
    for name in ("diffuse", "roughness", "specular"):
        assert (read_map(tmp_path / "a" / f"p_{name}.png", name) == read_map(tmp_path / "b" / f"p_{name}.png", name)).all()
    assert (read_map(tmp_path / "a" / "p_normal.png", "normal") != read_map(tmp_path / "b" / "p_normal.png", "normal")).any()


def test_bad_scales_are_a_one_line_usage_error(tmp_path, model):
    photo = random_photo(tmp_path / "p.png")
    for value, message in [("2,4", "include 1"), ("1,a", "integers"), ("1,1", "repeat")]:
        result = invoke(str(photo), "--model", str(model), "--scales", value)
        assert result.exit_code == 2
        assert message in result.stderr and "--scales" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "p_normal.png").exists()
