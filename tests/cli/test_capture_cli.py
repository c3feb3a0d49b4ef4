"""``surfacenet capture`` end to end: values, JSON records, stdin lists, skip, shards, options."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import random_photo, write_photo
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st
from onnx_models import local_reference

from surfacenet_cli.capture import InputEntry, parse_shard, shard_entries
from surfacenet_cli.cli import main
from surfacenet_cli.conventions import MAP_NAMES
from surfacenet_cli.io import FORMATS, read_map, read_metadata, read_pixels


def invoke(*args: str, stdin: str | None = None):
    return CliRunner().invoke(main, ["capture", *args], input=stdin)


def records(result) -> list[dict]:
    return [json.loads(line) for line in result.stdout.splitlines() if line.strip()]


def expected_maps(codes: np.ndarray) -> dict[str, np.ndarray]:
    """Independent float64 expectation for the per-pixel model on an 8-bit sRGB photo."""
    y = local_reference(codes.astype(np.float64) / 255.0 * 2.0 - 1.0)  # every map range is [0, 1]
    normal = y[..., 3:6] * 2.0 - 1.0
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    return {"diffuse": y[..., 0:3], "normal": normal, "roughness": y[..., 6:7], "specular": y[..., 7:10]}


def test_writes_all_maps_with_the_right_values(tmp_path, model):
    photo = random_photo(tmp_path / "wall.png", 70, 90)
    result = invoke(str(photo), "--model", str(model), "-o", str(tmp_path / "out"), "--format", "exr32",
                    "--tile", "32", "--overlap", "8", "--batch", "3")
    assert result.exit_code == 0, result.stderr
    import OpenImageIO as oiio

    codes = oiio.ImageBuf(str(photo)).get_pixels(oiio.UINT8)
    expected = expected_maps(codes)
    for name in MAP_NAMES:
        path = tmp_path / "out" / f"wall_{name}.exr"
        got = read_map(path, name)
        assert got.shape == expected[name].shape
        np.testing.assert_allclose(got, expected[name], rtol=0, atol=2e-4, err_msg=name)
        meta = read_metadata(path)
        assert meta["surfacenet:map"] == name
        assert meta["surfacenet:model"] == "test-model"
        assert meta["surfacenet:model_sha256"] == __import__("hashlib").sha256(model.read_bytes()).hexdigest()


def test_default_output_is_beside_the_photo_and_rescans_skip_outputs(tmp_path, model):
    random_photo(tmp_path / "a.jpg")
    result = invoke(str(tmp_path), "--model", str(model), "--json")
    assert result.exit_code == 0, result.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["a.jpg"] + [f"a_{m}.png" for m in MAP_NAMES])
    again = invoke(str(tmp_path), "--model", str(model), "--json")
    assert [r["input"] for r in records(again)] == [str(tmp_path / "a.jpg")]


def test_json_records_and_exit_code_of_a_mixed_batch(tmp_path, model):
    good = [random_photo(tmp_path / f"p{i}.png", seed=i) for i in range(2)]
    bad = tmp_path / "broken.png"
    bad.write_text("not an image")
    out = tmp_path / "out"
    result = invoke(str(good[0]), str(bad), str(good[1]), "--model", str(model), "-o", str(out), "--json")
    assert result.exit_code == 1
    recs = records(result)
    assert [r["input"] for r in recs] == [str(good[0]), str(bad), str(good[1])]
    assert [r["status"] for r in recs] == ["ok", "error", "ok"]
    for r in recs:
        assert set(r) >= {"input", "outputs", "seconds", "status", "error"}
    assert recs[0]["error"] is None and recs[0]["seconds"] > 0
    assert recs[0]["outputs"] == {m: str(out / f"p0_{m}.png") for m in MAP_NAMES}
    assert all(Path(p).is_file() for p in recs[2]["outputs"].values())
    assert "broken.png" in recs[1]["error"] and recs[1]["outputs"] == {}
    # The failure is reported at once and again in the closing list.
    assert "1 of 3 inputs failed" in result.stderr
    assert result.stderr.count("broken.png") == 2


def test_paths_from_stdin_with_awkward_names(tmp_path, model):
    names = ["with space.png", "semi;colon.png", "ünïcødé 写真.png", "-dash.png"]
    photos = [random_photo(tmp_path / n, seed=i) for i, n in enumerate(names)]
    stdin = "\n".join(str(p) for p in photos) + "\n\n"
    result = invoke("-", "--model", str(model), "--json", stdin=stdin)
    assert result.exit_code == 0, result.stderr
    assert [r["input"] for r in records(result)] == [str(p) for p in photos]
    for p in photos:
        for m in MAP_NAMES:
            assert (tmp_path / f"{p.stem}_{m}.png").is_file()


def test_skip_existing_resumes_a_batch(tmp_path, model):
    photos = [random_photo(tmp_path / f"p{i}.png", seed=i) for i in range(3)]
    out = tmp_path / "out"
    first = invoke(str(photos[0]), "--model", str(model), "-o", str(out))
    assert first.exit_code == 0
    mtimes = {p: p.stat().st_mtime_ns for p in out.iterdir()}
    (out / "p1_normal.png").write_bytes(b"stale")  # partial leftovers of p1: recomputed
    result = invoke(*map(str, photos), "--model", str(model), "-o", str(out), "--skip-existing", "--json")
    assert result.exit_code == 0, result.stderr
    assert [r["status"] for r in records(result)] == ["skipped", "ok", "ok"]
    assert {p: p.stat().st_mtime_ns for p in mtimes} == mtimes
    assert read_map(out / "p1_normal.png", "normal").shape == (40, 56, 3)
    # Without the flag, existing outputs are replaced.
    replaced = invoke(str(photos[0]), "--model", str(model), "-o", str(out), "--json")
    assert records(replaced)[0]["status"] == "ok"


def test_shards_partition_a_batch_exactly(tmp_path, model):
    folder = tmp_path / "in"
    folder.mkdir()
    photos = sorted(str(random_photo(folder / f"img{i:02d}.png", 20, 20, seed=i)) for i in range(7))
    seen = []
    for index in range(3):
        result = invoke(str(folder), "--model", str(model), "-o", str(tmp_path / "out"), "--json",
                        "--shard", f"{index}/3")
        assert result.exit_code == 0, result.stderr
        seen.append([r["input"] for r in records(result)])
    flat = [p for shard in seen for p in shard]
    assert sorted(flat) == photos and len(flat) == len(set(flat))
    assert sorted(len(s) for s in seen) == [2, 2, 3]


@settings(max_examples=50, deadline=None)
@given(names=st.lists(st.text("ab/._ ", min_size=1, max_size=6), max_size=30, unique=True),
       count=st.integers(1, 6), seed=st.randoms())
def test_shard_entries_is_an_order_independent_partition(names, count, seed):
    entries = [InputEntry(n, Path(n)) for n in names]
    shuffled = list(entries)
    seed.shuffle(shuffled)
    shards = [shard_entries(entries, i, count) for i in range(count)]
    again = [shard_entries(shuffled, i, count) for i in range(count)]
    assert sorted(e.source for s in shards for e in s) == sorted(names)
    assert sum(len(s) for s in shards) == len(names)
    assert [sorted(e.source for e in s) for s in shards] == [sorted(e.source for e in s) for s in again]
    assert max(map(len, shards)) - min(map(len, shards)) <= 1


@pytest.mark.parametrize("text", ["3/3", "-1/2", "1", "a/b", "0/0", "1/2/3"])
def test_bad_shard_is_a_usage_error(tmp_path, model, text):
    with pytest.raises(ValueError):
        parse_shard(text)
    result = invoke(str(random_photo(tmp_path / "p.png")), "--model", str(model), "--shard", text)
    assert result.exit_code == 2
    assert "shard" in result.stderr


def test_maps_subset_and_formats(tmp_path, model):
    photo = random_photo(tmp_path / "p.png")
    out = tmp_path / "out"
    result = invoke(str(photo), "--model", str(model), "-o", str(out), "--maps", "normal,roughness",
                    "--format", "tiff")
    assert result.exit_code == 0, result.stderr
    assert sorted(p.name for p in out.iterdir()) == ["p_normal.tif", "p_roughness.tif"]
    assert set(FORMATS) == {"png", "png16", "tiff", "exr", "exr32"}


@pytest.mark.parametrize("args, message", [
    (["--maps", "albedo"], "valid maps"),
    (["--format", "bmp"], "bmp"),
    (["--tile", "32", "--overlap", "20"], "half the tile"),
    (["--batch", "0"], "batch"),
    (["--normal-convention", "vulkan"], "vulkan"),
])
def test_bad_options_are_usage_errors(tmp_path, model, args, message):
    result = invoke(str(random_photo(tmp_path / "p.png")), "--model", str(model), *args)
    assert result.exit_code == 2
    assert message in result.stderr
    assert not any(tmp_path.glob("p_*"))


def test_no_path_is_a_usage_error():
    assert invoke().exit_code == 2


def test_directx_flips_green_only(tmp_path, model):
    photo = random_photo(tmp_path / "p.png")
    for convention in ("opengl", "directx"):
        result = invoke(str(photo), "--model", str(model), "-o", str(tmp_path / convention), "--maps", "normal",
                        "--format", "exr32", "--normal-convention", convention)
        assert result.exit_code == 0, result.stderr
    gl = read_pixels(tmp_path / "opengl" / "p_normal.exr")  # raw XYZ as stored
    dx = read_pixels(tmp_path / "directx" / "p_normal.exr")
    assert read_metadata(tmp_path / "directx" / "p_normal.exr")["surfacenet:normal_convention"] == "directx"
    np.testing.assert_allclose(dx[..., 1], -gl[..., 1], atol=1e-6)
    np.testing.assert_allclose(dx[..., [0, 2]], gl[..., [0, 2]], atol=1e-6)


def test_output_collisions_fail_instead_of_overwriting(tmp_path, model):
    a_png = random_photo(tmp_path / "a.png", seed=1)
    a_jpg = random_photo(tmp_path / "a.jpg", seed=2)
    result = invoke(str(a_png), str(a_jpg), "--model", str(model), "--json")
    assert result.exit_code == 1
    status = {r["input"]: r for r in records(result)}
    assert status[str(a_jpg)]["status"] == "ok"  # first in sorted order wins
    assert status[str(a_png)]["status"] == "error"
    assert "would also be written by" in status[str(a_png)]["error"]


def test_unexpected_exception_is_one_line_with_its_type(tmp_path, model, monkeypatch):
    import surfacenet_cli.capture as capture_module

    def boom(*args, **kwargs):
        raise ZeroDivisionError("simulated bug")

    monkeypatch.setattr(capture_module, "capture_image", boom)
    result = invoke(str(random_photo(tmp_path / "p.png")), "--model", str(model))
    assert result.exit_code == 1
    assert result.stderr.strip().splitlines() == [f"error: {tmp_path / 'p.png'}: unexpected ZeroDivisionError: simulated bug"]


def test_subprocess_pipeline(tmp_path, model, run_cli):
    photos = [random_photo(tmp_path / f"p {i}.png", seed=i) for i in range(2)]
    proc = run_cli("capture", "-", "--model", str(model), "--json", "--threads", "1",
                   stdin="".join(f"{p}\n" for p in photos))
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""  # stderr is not a terminal: no progress bars
    assert [json.loads(line)["status"] for line in proc.stdout.splitlines()] == ["ok", "ok"]
    env_run = run_cli("capture", str(photos[0]), "--skip-existing", "--json", env={"SURFACENET_MODEL": str(model)})
    assert env_run.returncode == 0, env_run.stderr
    assert json.loads(env_run.stdout)["status"] == "skipped"


def test_progress_bars_only_on_a_terminal(tmp_path, model, monkeypatch):
    import surfacenet_cli.commands.capture as command

    photo = random_photo(tmp_path / "p.png")
    runner = CliRunner()
    plain = runner.invoke(main, ["capture", str(photo), "--model", str(model)])
    assert plain.exit_code == 0 and plain.stderr == ""  # CliRunner's stderr is not a terminal
    monkeypatch.setattr(command, "_stderr_is_terminal", lambda: True)
    result = runner.invoke(main, ["capture", str(photo), "--model", str(model), "--tile", "16", "--overlap", "4"])
    assert result.exit_code == 0
    assert "photos" in result.stderr and "1/1" in result.stderr
    quiet = runner.invoke(main, ["capture", str(photo), "--model", str(model), "--quiet"])
    assert quiet.exit_code == 0 and quiet.stderr == ""


def test_seamless_and_size_options_run(tmp_path, model):
    photo = random_photo(tmp_path / "p.png", 33, 47)
    result = invoke(str(photo), "--model", str(model), "--seamless", "--json", "--tile", "16", "--overlap", "8")
    assert result.exit_code == 0, result.stderr
    rec = records(result)[0]
    assert (rec["width"], rec["height"]) == (47, 33) and rec["tiles"] > 1
    assert os.path.isfile(rec["outputs"]["diffuse"])


def test_folder_scan_recursive_hidden_and_own_outputs(tmp_path, model):
    root = tmp_path / "shots"
    (root / "sub" / "deeper").mkdir(parents=True)
    (root / ".hidden").mkdir()
    top = random_photo(root / "top.png")
    deep = random_photo(root / "sub" / "deeper" / "deep.jpg")
    random_photo(root / ".secret.png")
    random_photo(root / ".hidden" / "h.png")
    (root / "notes.txt").write_text("not an image")
    random_photo(root / "top_normal.png")  # looks like an output of top.png: not an input
    lone = random_photo(root / "sub" / "wall_normal.png")  # no wall.* beside it: a photo
    flat = invoke(str(root), "--model", str(model), "-o", str(tmp_path / "o1"), "--json")
    assert [r["input"] for r in records(flat)] == [str(top)]
    deep_run = invoke(str(root), "-r", "--model", str(model), "-o", str(tmp_path / "o2"), "--json")
    assert deep_run.exit_code == 0, deep_run.stderr
    assert sorted(r["input"] for r in records(deep_run)) == sorted([str(top), str(deep), str(lone)])


def test_an_output_may_not_overwrite_another_input(tmp_path, model):
    a = random_photo(tmp_path / "a.png", seed=1)
    a_normal = random_photo(tmp_path / "a_normal.png", seed=2)  # given explicitly: it is an input
    photo_bytes = a_normal.read_bytes()
    result = invoke(str(a), str(a_normal), "--model", str(model), "--json")
    assert result.exit_code == 1
    status = {r["input"]: r for r in records(result)}
    assert "would overwrite the input" in status[str(a)]["error"]
    assert status[str(a_normal)]["status"] == "ok"
    assert a_normal.read_bytes() == photo_bytes  # still the photo, not a map of a.png
    assert not (tmp_path / "a_diffuse.png").exists()


def test_empty_stdin_is_nothing_to_do(model):
    result = invoke("-", "--model", str(model), stdin="")
    assert result.exit_code == 0
    assert "nothing to capture" in result.stderr


def test_seamless_maps_equal_a_circular_blur_end_to_end(tmp_path):
    from onnx_models import blur_generator, circular_box_blur

    model = blur_generator(tmp_path / "blur.onnx", 3)
    codes = np.random.default_rng(9).integers(0, 256, size=(30, 44, 3), dtype=np.uint8)
    photo = write_photo(tmp_path / "tex.png", codes)
    result = invoke(str(photo), "--model", str(model), "--seamless", "--format", "exr32", "--maps", "diffuse",
                    "--tile", "16", "--overlap", "8", "-o", str(tmp_path / "o"))
    assert result.exit_code == 0, result.stderr
    got = read_map(tmp_path / "o" / "tex_diffuse.exr", "diffuse")
    # Model input 2c - 1 in [-1, 1], blurred, declared range [-1, 1] -> diffuse [0, 1]: blur(c).
    expected = circular_box_blur(codes / 255.0, 3)[..., :3]
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5)


def test_flips_option_averages_and_is_recorded(tmp_path, model):
    """With --flips 4 the per-pixel model's scalar maps are unchanged (they follow any flip) and
    its normals' x and y cancel; the count is written into the files' metadata."""
    photo = random_photo(tmp_path / "wall.png", 40, 48)
    result = invoke(str(photo), "--model", str(model), "-o", str(tmp_path / "out"), "--format", "exr32",
                    "--tile", "32", "--overlap", "8", "--flips", "4")
    assert result.exit_code == 0, result.stderr
    import OpenImageIO as oiio

    expected = expected_maps(oiio.ImageBuf(str(photo)).get_pixels(oiio.UINT8))
    got = read_map(tmp_path / "out" / "wall_roughness.exr", "roughness")
    np.testing.assert_allclose(got, expected["roughness"], rtol=0, atol=2e-4)
    normal = read_map(tmp_path / "out" / "wall_normal.exr", "normal")
    np.testing.assert_allclose(normal[..., :2], 0.0, atol=1e-4)
    assert str(read_metadata(tmp_path / "out" / "wall_normal.exr")["surfacenet:flips"]) == "4"
    bad = invoke(str(photo), "--model", str(model), "--flips", "3")
    assert bad.exit_code == 2 and "--flips" in bad.stderr
