"""``surfacenet eval`` and ``surfacenet render`` end to end, on tiny self-made data and a tiny ONNX model."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
from click.testing import CliRunner

pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from surfacenet_cli import io as sio  # noqa: E402
from surfacenet_cli.cli import main  # noqa: E402
from surfacenet_cli.contract import METADATA_KEY, default_contract  # noqa: E402
from surfacenet_cli.conventions import MAP_NAMES  # noqa: E402

TILE = 64


def write_image(path: Path, values: np.ndarray) -> np.ndarray:
    values = np.atleast_3d(np.asarray(values, dtype=np.float64))
    codes = np.round(np.clip(values, 0, 1) * 255).astype(np.uint8)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), oiio.ImageSpec(codes.shape[1], codes.shape[0], codes.shape[2], "uint8"))
    assert out.write_image(codes)
    out.close()
    return codes / 255.0


def constant_model(path: Path) -> Path:
    """A 1x1-conv generator: diffuse = (x + 1) / 2 (the photo as stored, sRGB), normal (0, 0, 1),
    roughness 0.5, specular 0.04 -- i.e. the trivial baseline except for the diffuse."""
    weight = np.zeros((10, 3, 1, 1), np.float32)
    bias = np.zeros(10, np.float32)
    for c in range(3):
        weight[c, c, 0, 0] = 0.5
        bias[c] = 0.5
    bias[5], bias[6], bias[7:10] = 1.0, 0.5, 0.04
    nodes = [helper.make_node("Conv", ["image", "w", "b"], ["maps"], kernel_shape=[1, 1])]
    graph = helper.make_graph(
        nodes, "tiny",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, "H", "W"])],
        [helper.make_tensor_value_info("maps", TensorProto.FLOAT, ["N", 10, "H", "W"])],
        initializer=[numpy_helper.from_array(weight, "w"), numpy_helper.from_array(bias, "b")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    helper.set_model_props(model, {METADATA_KEY: default_contract(name="tiny", tile_size=TILE, tile_overlap=16).to_json()})
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def make_strips(folder: Path, names=("a", "b"), tile: int = TILE) -> dict[str, dict[str, np.ndarray]]:
    """5-tile strips [render | normal | diffuse | roughness | specular]; returns the stored tiles."""
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for i, name in enumerate(names):
        rng = np.random.default_rng(i)
        n = np.concatenate([rng.uniform(-0.4, 0.4, (tile, tile, 2)), np.ones((tile, tile, 1))], -1)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        tiles = [rng.uniform(0, 1, (tile, tile, 3)), (n + 1) / 2, rng.uniform(0.1, 0.9, (tile, tile, 3)),
                 np.repeat(rng.uniform(0.2, 0.8, (tile, tile, 1)), 3, -1), rng.uniform(0.02, 0.1, (tile, tile, 3))]
        stored = write_image(folder / f"{name}.png", np.concatenate(tiles, axis=1))
        out[name] = {k: stored[:, j * tile : (j + 1) * tile] for j, k in enumerate(["render", *MAP_NAMES_STRIP])}
    return out


MAP_NAMES_STRIP = ("normal", "diffuse", "roughness", "specular")


def run(args):
    result = CliRunner().invoke(main, args, catch_exceptions=False)
    return result


def test_eval_runs_a_model_over_strips_and_matches_independent_numbers(tmp_path):
    tiles = make_strips(tmp_path / "strips")
    model = constant_model(tmp_path / "tiny.onnx")
    out = tmp_path / "eval.json"
    result = run(["eval", "--model", str(model), "--data", str(tmp_path / "strips"), "--json-out", str(out), "-q"])
    assert result.exit_code == 0, result.output
    assert "RMSE diffuse" in result.output and "baseline" in result.output and "MS-SSIM normal" in result.output
    doc = json.loads(out.read_text())
    (report,) = doc["results"]
    assert report["lighting"] == "flash" and report["summary"]["all"]["n"] == 2
    rows = {r["name"]: r for r in report["samples"]}
    for name, stored in tiles.items():
        row = rows[name]
        assert row["photo_source"] == "stored render"
        # The model's diffuse is the stored photo (sRGB codes as values), the truth the stored tile.
        expected = math.sqrt(np.mean((stored["render"] - stored["diffuse"]) ** 2))
        assert row["model"]["diffuse"] == pytest.approx(expected, abs=2e-3)
        # Elsewhere the model is the trivial baseline: identical numbers.
        for key in ("normal", "roughness", "specular"):
            assert row["model"][key] == pytest.approx(row["baseline"][key], abs=1e-6)
        expected_rough = math.sqrt(np.mean((stored["roughness"][..., 0] - 0.5) ** 2))
        assert row["baseline"]["roughness"] == pytest.approx(expected_rough, abs=1e-5)
    ratio = report["summary"]["all"]["ratio"]
    assert ratio["normal"] == pytest.approx(1.0, abs=1e-6)


def test_eval_bars_fail_for_the_baseline_and_pass_for_perfect_predictions(tmp_path):
    make_strips(tmp_path / "strips")
    model = constant_model(tmp_path / "tiny.onnx")
    failed = run(["eval", "--model", str(model), "--data", str(tmp_path / "strips"), "--bars", "--no-msssim"])
    assert failed.exit_code == 1
    assert "FAIL flash all normal: 1.000 x baseline (bar <= 0.80)" in failed.output
    # A flat normal has no correlation with the truth, and the correlation bar is absolute.
    assert "FAIL flash all normal_corr: +0.000 (bar >= 0.50)" in failed.output

    # Perfect predictions, written as capture writes them ({name}_{map}.png16), for strip "a" only.
    preds = tmp_path / "preds"
    preds.mkdir()
    from surfacenet_cli.training.materials import load_strip

    sample = load_strip(tmp_path / "strips" / "a.png")
    for map_name in MAP_NAMES:
        sio.write_map(preds / f"a_{map_name}.png", map_name, sample.maps[map_name], fmt="png16")
    result = CliRunner().invoke(
        main, ["eval", "--predictions", str(preds), "--data", str(tmp_path / "strips"), "--bars", "--lighting", "flash"],
        catch_exceptions=False)
    assert result.exit_code == 0, result.output + result.stderr
    assert "warning:" in result.stderr and "b_" in result.stderr  # b's predictions are missing: skipped
    assert "(1 sample)" in result.output
    # 4 maps + rendering ratios, and the true normals correlate perfectly with themselves.
    assert result.stdout.count("PASS") == 6 and "FAIL" not in result.stdout
    assert "PASS flash all normal_corr: +1.000 (bar >= 0.50)" in result.stdout


def test_eval_split_file_with_des19_pairs_and_rendered_materials(tmp_path):
    data = tmp_path / "data"
    rng = np.random.default_rng(3)
    (data / "des19" / "gt").mkdir(parents=True)
    (data / "des19" / "input").mkdir(parents=True)
    # gt strips at 2x the input render, 4 tiles; input strips: first tile = photo.
    for name in ("1_x", "2_y"):
        n = np.concatenate([rng.uniform(-0.3, 0.3, (64, 64, 2)), np.ones((64, 64, 1))], -1)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        write_image(data / "des19" / "gt" / f"{name}.png", np.concatenate(
            [(n + 1) / 2, rng.uniform(0, 1, (64, 64, 3)), rng.uniform(0, 1, (64, 64, 3)),
             np.full((64, 64, 3), 0.04)], axis=1))
    write_image(data / "des19" / "input" / "1_x.png", rng.uniform(0, 1, (32, 160, 3)))
    pbr = data / "pbr" / "src__mat"
    pbr.mkdir(parents=True)
    write_image(pbr / "basecolor.png", rng.uniform(0, 1, (48, 48, 3)))
    write_image(pbr / "normal.png", np.concatenate([np.full((48, 48, 2), 0.5), np.ones((48, 48, 1))], -1))
    write_image(pbr / "roughness.png", rng.uniform(0, 1, (48, 48)))
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"validation": {"des19": ["1_x", "2_y", "9_missing"], "pbr": ["src__mat"]},
                                 "train": {"des19": [], "pbr": []}, "real_holdout": []}))
    model = constant_model(tmp_path / "tiny.onnx")
    out = tmp_path / "e.json"
    result = CliRunner().invoke(
        main, ["eval", "--model", str(model), "--split", str(split), "--data", str(data), "--size", "32",
               "--lighting", "both", "--json-out", str(out), "--no-msssim"], catch_exceptions=False)
    assert result.exit_code == 0, result.output + result.stderr
    assert "9_missing" in result.stderr and "2_y" in result.stderr  # missing strip; no authors' render
    doc = json.loads(out.read_text())
    flash, natural = doc["results"]
    assert (flash["lighting"], natural["lighting"]) == ("flash", "natural")
    assert set(flash["summary"]) == {"des19", "pbr", "all"} and flash["summary"]["all"]["n"] == 3
    sources = {r["name"]: r["photo_source"] for r in flash["samples"]}
    assert sources["1_x"] == "authors' render" and sources["2_y"].startswith("rendered (flash")
    assert all(r["photo_source"].startswith("rendered (natural") for r in natural["samples"])
    assert all(r["size"] == [32, 32] for r in flash["samples"] + natural["samples"])
    assert "natural lighting, all" in result.output
    # Deterministic: the same command gives the same numbers.
    out2 = tmp_path / "e2.json"
    again = run(["eval", "--model", str(model), "--split", str(split), "--data", str(data), "--size", "32",
                 "--lighting", "both", "--json-out", str(out2), "--no-msssim", "-q"])
    assert again.exit_code == 0
    assert json.loads(out2.read_text())["results"] == doc["results"]


def test_eval_errors_are_one_line(tmp_path):
    model = constant_model(tmp_path / "tiny.onnx")
    result = CliRunner().invoke(main, ["eval", "--model", str(model), "--data",
                                                       str(tmp_path / "nothing")])
    assert result.exit_code == 1
    assert result.stderr.startswith("error: ") and "nothing" in result.stderr and result.stderr.count("\n") == 1
    make_strips(tmp_path / "strips")
    (tmp_path / "bad.onnx").write_bytes(b"not a model")
    result = CliRunner().invoke(main, ["eval", "--model", str(tmp_path / "bad.onnx"), "--data",
                                                       str(tmp_path / "strips")])
    assert result.exit_code == 1 and "bad.onnx" in result.stderr and "Traceback" not in result.stderr


def test_render_writes_a_contact_sheet_of_the_expected_size(tmp_path):
    make_strips(tmp_path / "strips", names=("m",))
    photo = tmp_path / "photo.png"
    write_image(photo, np.random.default_rng(0).uniform(0, 1, (40, 50, 3)))
    out = tmp_path / "sheet.png"
    result = CliRunner().invoke(
        main, ["render", str(tmp_path / "strips" / "m.png"), "--input", str(photo), "-o", str(out), "--size", "32"],
        catch_exceptions=False)
    assert result.exit_code == 0, result.stderr
    sheet = sio.read_pixels(out)
    # input + 4 maps + 5 flash + 2 natural renders
    assert sheet.shape == (32, 32 * 12, 3)
    # The roughness tile is grey; the flash renders are not black.
    rough = sheet[:, 3 * 32 : 4 * 32]
    np.testing.assert_allclose(rough[..., 0], rough[..., 1], atol=1 / 255)
    assert sheet[:, 5 * 32 : 10 * 32].mean() > 0.02


def test_render_accepts_a_capture_stem_and_map_files(tmp_path):
    rng = np.random.default_rng(1)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    n = np.concatenate([rng.uniform(-0.3, 0.3, (24, 24, 2)), np.ones((24, 24, 1))], -1)
    maps = {"diffuse": rng.uniform(0, 1, (24, 24, 3)), "normal": n / np.linalg.norm(n, axis=-1, keepdims=True),
            "roughness": rng.uniform(0, 1, (24, 24, 1)), "specular": np.full((24, 24, 3), 0.04)}
    for name, values in maps.items():
        sio.write_map(out_dir / f"photo_{name}.png", name, values.astype(np.float32), fmt="png")
    sheet = tmp_path / "s.png"
    result = run(["render", str(out_dir / "photo"), "-o", str(sheet), "--size", "16", "--natural", "0", "--flash", "1"])
    assert result.exit_code == 0
    assert sio.read_pixels(sheet).shape == (16, 16 * 5, 3)
    files = [str(out_dir / f"photo_{name}.png") for name in MAP_NAMES]
    result = run(["render", *files, "-o", str(sheet), "--size", "16", "--natural", "1", "--flash", "0"])
    assert result.exit_code == 0
    assert sio.read_pixels(sheet).shape == (16, 16 * 5, 3)


def test_render_errors_are_one_line_and_write_nothing(tmp_path):
    out = tmp_path / "s.png"
    result = CliRunner().invoke(main, ["render", str(tmp_path / "nope"), "-o", str(out)])
    assert result.exit_code == 1 and result.stderr.startswith("error: ") and "nope" in result.stderr
    assert not out.exists()
    make_strips(tmp_path / "strips", names=("m",))
    result = CliRunner().invoke(main, ["render", str(tmp_path / "strips" / "m.png"), "-o",
                                                       str(tmp_path / "missing_dir" / "s.png")])
    assert result.exit_code == 1 and "missing_dir" in result.stderr


def test_saved_inputs_captured_and_compared_give_the_model_numbers(tmp_path):
    """--save-inputs, then capture, then --predictions: the same numbers as running the model."""
    make_strips(tmp_path / "strips")
    model = constant_model(tmp_path / "tiny.onnx")
    photos, preds = tmp_path / "photos", tmp_path / "preds"
    result = run(["eval", "--data", str(tmp_path / "strips"), "--save-inputs", str(photos)])
    assert result.exit_code == 0 and sorted(p.name for p in photos.iterdir()) == ["a.png", "b.png"]
    result = run(["capture", str(photos), "-o", str(preds), "--model", str(model), "--format", "png16", "-q"])
    assert result.exit_code == 0, result.output
    direct, compared = tmp_path / "direct.json", tmp_path / "compared.json"
    assert run(["eval", "--model", str(model), "--data", str(tmp_path / "strips"), "--no-msssim",
                "--json-out", str(direct), "-q"]).exit_code == 0
    assert run(["eval", "--predictions", str(preds), "--data", str(tmp_path / "strips"), "--no-msssim",
                "--json-out", str(compared), "-q"]).exit_code == 0
    a = json.loads(direct.read_text())["results"][0]["summary"]["all"]
    b = json.loads(compared.read_text())["results"][0]["summary"]["all"]
    for key, value in a["model"].items():
        assert b["model"][key] == pytest.approx(value, abs=1e-3), key
    assert b["baseline"] == a["baseline"]


@pytest.mark.parametrize("args", [["eval", "--data", "x"], ["render", "x", "-o", "y.png"]])
def test_without_torch_the_commands_say_which_extra_to_install(args):
    import subprocess
    import sys

    code = ("import sys; sys.modules['torch'] = None; from surfacenet_cli.cli import main; "
            f"main({args!r}, prog_name='surfacenet')")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert "needs PyTorch" in proc.stderr and "surfacenet[train]" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_undefined_msssim_of_tiny_images_is_null_in_the_json(tmp_path):
    make_strips(tmp_path / "strips", names=("t",), tile=24)
    out = tmp_path / "e.json"
    result = run(["eval", "--model", str(constant_model(tmp_path / "m.onnx")), "--data", str(tmp_path / "strips"),
                  "--json-out", str(out), "-q"])
    assert result.exit_code == 0, result.output
    text = out.read_text()
    assert "NaN" not in text
    summary = json.loads(text)["results"][0]["summary"]["all"]
    assert summary["model"]["msssim_diffuse"] is None and summary["model"]["diffuse"] > 0


def test_eval_flips_leave_an_equivariant_model_unchanged(tmp_path):
    """The test model (diffuse = photo, flat normal, constants) follows any flip exactly, so
    averaging over 8 flipped/transposed copies must give the same numbers."""
    make_strips(tmp_path / "strips")
    model = constant_model(tmp_path / "tiny.onnx")
    docs = []
    for flips in ("1", "8"):
        out = tmp_path / f"eval{flips}.json"
        result = run(["eval", "--model", str(model), "--data", str(tmp_path / "strips"), "--json-out", str(out),
                      "-q", "--no-msssim", "--flips", flips])
        assert result.exit_code == 0, result.output
        docs.append(json.loads(out.read_text())["results"][0]["samples"])
    for plain, averaged in zip(*docs, strict=True):
        for key, value in plain["model"].items():
            assert averaged["model"][key] == pytest.approx(value, abs=1e-5), key


def test_eval_lighting_all_adds_whole_phone_photos_of_the_laid_out_materials(tmp_path):
    strips = tmp_path / "strips"
    # 4-tile strips (no stored photo): every lighting renders them with ours.
    rng = np.random.default_rng(9)
    strips.mkdir()
    for name in ("p", "q"):
        n = np.concatenate([rng.uniform(-0.3, 0.3, (32, 32, 2)), np.ones((32, 32, 1))], -1)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        write_image(strips / f"{name}.png", np.concatenate(
            [(n + 1) / 2, rng.uniform(0, 1, (32, 32, 3)), rng.uniform(0, 1, (32, 32, 3)),
             rng.uniform(0.02, 0.2, (32, 32, 3))], axis=1))
    model = constant_model(tmp_path / "tiny.onnx")
    out = tmp_path / "e.json"
    result = run(["eval", "--model", str(model), "--data", str(strips), "--size", "32", "--lighting", "all",
                  "--json-out", str(out), "--no-msssim", "--bars", "-q"])
    doc = json.loads(out.read_text())
    flash, natural, phone = doc["results"]
    assert (flash["lighting"], natural["lighting"], phone["lighting"]) == ("flash", "natural", "phone")
    assert "phone lighting, all" in result.output
    assert all(r["size"] == [128, 128] and r["photo_source"].startswith("rendered (phone")
               for r in phone["samples"])
    # The truth is the 32² material laid out 4 x 4, so a prediction that does not look at the photo
    # (the baseline's flat normal, roughness 0.5, specular 0.04) has the RMSEs it has on one copy.
    for mine, theirs in zip(phone["samples"], natural["samples"], strict=True):
        for key in ("normal", "roughness", "specular"):
            assert mine["baseline"][key] == pytest.approx(theirs["baseline"][key], rel=1e-5)
    # Bars exist for flash and natural light only.
    assert {b["lighting"] for b in doc["bars"]} == {"flash", "natural"}


def test_the_ship_rule_reads_what_eval_json_out_writes(tmp_path):
    from surfacenet_cli.training.ship_rule import ship_decision

    make_strips(tmp_path / "strips")
    model = constant_model(tmp_path / "tiny.onnx")
    out = tmp_path / "e.json"
    result = run(["eval", "--model", str(model), "--data", str(tmp_path / "strips"), "--lighting", "both",
                  "--json-out", str(out), "--no-msssim", "-q"])
    assert result.exit_code == 0, result.output
    doc = json.loads(out.read_text())
    means = {r["lighting"]: r["summary"]["all"]["model"] for r in doc["results"]}
    decision = ship_decision(out, out)
    assert len(decision.checks) == 11
    assert all(c.candidate == c.baseline == means[c.lighting][c.metric] for c in decision.checks)
    # Against itself: the renderings and the normal correlation are not better, the maps within 5 %.
    assert {(c.lighting, c.metric) for c in decision.failed} == {
        ("flash", "rendering"), ("natural", "rendering"), ("flash", "normal_corr")}
