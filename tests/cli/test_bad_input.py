"""Every bad input of issue 2: one line on stderr naming the file, the right exit code, no partial
output, no traceback; and the unusual inputs that must work (16-bit, float, CMYK, alpha, EXIF)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
from cli_helpers import random_photo, write_photo
from click.testing import CliRunner
from image_files import cmyk_jpeg
from onnx_models import blur_generator, contract_json, conv_generator, wrong_channels_generator

from surfacenet_cli.cli import main
from surfacenet_cli.conventions import MAP_NAMES
from surfacenet_cli.io import read_map


def invoke(*args: str):
    return CliRunner().invoke(main, ["capture", *args])


def all_files(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def assert_one_line_failure(result, *fragments: str, code: int = 1) -> str:
    assert result.exit_code == code, (result.exit_code, result.stderr)
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


def _jpeg_bytes(tmp_path: Path) -> bytes:
    path = random_photo(tmp_path / "src.jpg", 64, 64)
    data = path.read_bytes()
    path.unlink()
    return data


BAD_FILES = {
    "zero-byte.png": (lambda tmp: b"", "empty file"),
    "truncated.jpg": (lambda tmp: _jpeg_bytes(tmp)[:700], "truncated"),
    "text.png": (lambda tmp: b"this is a text file, not a PNG\n", "not a readable image"),
    "data.xyz": (lambda tmp: b"\x00\x01\x02 unknown", "unsupported image format .xyz"),
}


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_unreadable_files(tmp_path, model, name):
    make, reason = BAD_FILES[name]
    bad = tmp_path / name
    bad.write_bytes(make(tmp_path))
    out = tmp_path / "out"
    result = invoke(str(bad), "--model", str(model), "-o", str(out))
    assert_one_line_failure(result, str(bad), reason)
    assert all_files(out) == []


def test_missing_path_and_folder_without_images(tmp_path, model):
    missing = tmp_path / "nope.jpg"
    assert_one_line_failure(invoke(str(missing), "--model", str(model)), str(missing), "no such file")
    empty = tmp_path / "empty"
    (empty / "sub").mkdir(parents=True)
    (empty / "notes.txt").write_text("no images here")
    assert_one_line_failure(invoke(str(empty), "--model", str(model)), str(empty), "has no images")
    assert_one_line_failure(invoke(str(empty), "--recursive", "--model", str(model)), str(empty), "no images")
    assert all_files(empty) == ["notes.txt", "sub"]


def test_missing_photos_create_no_output_folder(tmp_path, model):
    out = tmp_path / "out"
    assert_one_line_failure(invoke(str(tmp_path / "nope.jpg"), "-o", str(out), "--model", str(model)), "no such file")
    assert not out.exists()
    # One photo that exists is enough for the folder to be made (and the missing one still fails).
    photo = random_photo(tmp_path / "a.png", 32, 32)
    result = invoke(str(photo), str(tmp_path / "nope.jpg"), "-o", str(out), "--model", str(model))
    assert result.exit_code == 1, result.stderr
    assert (out / "a_diffuse.png").is_file()


def test_tiny_image_is_refused(tmp_path, model):
    tiny = write_photo(tmp_path / "one.png", np.full((1, 1, 3), 128, np.uint8))
    assert_one_line_failure(invoke(str(tiny), "--model", str(model)), str(tiny), "too small")
    assert all_files(tmp_path) == ["one.png"]


def test_dimensions_over_the_limit(tmp_path, model):
    photo = random_photo(tmp_path / "big.png", 40, 50)
    assert_one_line_failure(invoke(str(photo), "--model", str(model), "--max-pixels", "1999"),
                            str(photo), "over the limit of 1999 pixels")
    assert all_files(tmp_path) == ["big.png"]
    ok = invoke(str(photo), "--model", str(model), "--max-pixels", "2000")
    assert ok.exit_code == 0, ok.stderr


def test_bad_input_in_a_subprocess_never_prints_a_traceback(tmp_path, model, run_cli):
    # The same files through the real entry point: C libraries may write to fd 2 directly.
    bad = []
    for name, (make, _) in sorted(BAD_FILES.items()):
        path = tmp_path / name
        path.write_bytes(make(tmp_path))
        bad.append(path)
    good = random_photo(tmp_path / "good.png")
    out = tmp_path / "out"
    proc = run_cli("capture", *map(str, bad), str(good), str(tmp_path / "missing.png"), "--model", str(model),
                   "-o", str(out), "--json")
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    errors = [line for line in lines if line.startswith("error: ")]
    assert len(errors) == len(bad) + 1
    for path in [*bad, tmp_path / "missing.png"]:
        assert sum(str(path) in line for line in errors) == 1
    assert "5 of 6 inputs failed" in proc.stderr
    statuses = {json.loads(line)["input"]: json.loads(line)["status"] for line in proc.stdout.splitlines()}
    assert statuses[str(good)] == "ok"
    assert sorted(all_files(out)) == sorted(f"good_{m}.png" for m in MAP_NAMES)


@pytest.mark.parametrize("build, reason", [
    (lambda p: p, "does not exist"),
    (lambda p: (p.write_bytes(b"\x00garbage" * 100), p)[1], "not a loadable ONNX model"),
    (lambda p: conv_generator(p, np.ones((10, 3, 1, 1), np.float32), np.zeros(10, np.float32),
                              input_name="rgb", metadata=contract_json()), "input is named 'rgb'"),
    (lambda p: conv_generator(p, np.ones((10, 3, 1, 1), np.float32), np.zeros(10, np.float32),
                              output_name="svbrdf", metadata=contract_json()), "no output 'maps'"),
    (wrong_channels_generator, "8 channels"),
    (lambda p: conv_generator(p, np.ones((10, 3, 1, 1), np.float32), np.zeros(10, np.float32), metadata=None),
     "no 'surfacenet' metadata"),
])
def test_bad_models(tmp_path, build, reason):
    model_path = build(tmp_path / "model.onnx")
    photo = random_photo(tmp_path / "p.png")
    result = invoke(str(photo), "--model", str(model_path), "-o", str(tmp_path / "out"))
    assert_one_line_failure(result, str(tmp_path / "model.onnx"), reason)
    assert not (tmp_path / "out").exists() or all_files(tmp_path / "out") == []


def test_unwritable_output_locations(tmp_path, model):
    photo = random_photo(tmp_path / "p.png")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert_one_line_failure(invoke(str(photo), "--model", str(model), "-o", str(blocker / "sub")),
                            str(blocker / "sub"), "cannot create the output folder")
    # An existing folder where an output file should go: nothing is written, old outputs survive.
    out = tmp_path / "out"
    out.mkdir()
    (out / "p_diffuse.png").write_bytes(b"old diffuse")
    (out / "p_normal.png").mkdir()
    line = assert_one_line_failure(invoke(str(photo), "--model", str(model), "-o", str(out)), str(photo))
    assert "p_normal.png" in line and "folder" in line
    assert all_files(out) == ["p_diffuse.png", "p_normal.png"]
    assert (out / "p_diffuse.png").read_bytes() == b"old diffuse"


def test_read_only_folder(tmp_path, model):
    folder = tmp_path / "ro"
    folder.mkdir()
    photo = random_photo(folder / "p.png")
    folder.chmod(0o555)
    try:
        if os.access(folder, os.W_OK):
            pytest.skip("running as a user who can write anywhere (root)")
        assert_one_line_failure(invoke(str(photo), "--model", str(model)), str(photo), "not writable")
        assert all_files(folder) == ["p.png"]
    finally:
        folder.chmod(0o755)


def test_failing_map_leaves_no_partial_output(tmp_path):
    # A model whose normal channels are NaN (sqrt of a negative): diffuse is fine, normal fails.
    weight = np.zeros((10, 3, 1, 1), np.float32)
    bias = np.full(10, 0.25, np.float32)
    bias[3:6] = -1.0
    path = tmp_path / "nan.onnx"
    conv_generator(path, weight, bias, activation="Sqrt", metadata=contract_json(map_range=(0.0, 1.0)))
    photo = random_photo(tmp_path / "p.png")
    out = tmp_path / "out"
    out.mkdir()
    (out / "p_diffuse.png").write_bytes(b"previous run")
    line = assert_one_line_failure(invoke(str(photo), "--model", str(path), "-o", str(out)), str(photo))
    assert "NaN" in line and "p_normal.png" in line and ".partial" not in line
    assert all_files(out) == ["p_diffuse.png"]  # no temporary files left, the old file untouched
    assert (out / "p_diffuse.png").read_bytes() == b"previous run"


# --- unusual inputs that must work --------------------------------------------------------------------


def _capture(tmp_path: Path, model: Path, photo: Path, out: str) -> dict[str, np.ndarray]:
    result = invoke(str(photo), "--model", str(model), "-o", str(tmp_path / out), "--format", "exr32")
    assert result.exit_code == 0, result.stderr
    assert result.stderr == ""
    return {m: read_map(tmp_path / out / f"{photo.stem}_{m}.exr", m) for m in MAP_NAMES}


def _assert_same(a: dict, b: dict, atol: float) -> None:
    for m in MAP_NAMES:
        np.testing.assert_allclose(a[m], b[m], rtol=0, atol=atol, err_msg=m)


def test_sixteen_bit_and_float_inputs_work(tmp_path, model):
    rng = np.random.default_rng(4)
    codes8 = rng.integers(0, 256, size=(24, 36, 3), dtype=np.uint8)
    ref = _capture(tmp_path, model, write_photo(tmp_path / "p8.png", codes8), "o8")
    codes16 = (codes8.astype(np.uint16) * 257)  # the same values in 16 bits
    _assert_same(_capture(tmp_path, model, write_photo(tmp_path / "p16.png", codes16), "o16"), ref, 1e-5)
    _assert_same(_capture(tmp_path, model, write_photo(tmp_path / "p16.tif", codes16), "otif"), ref, 1e-5)
    # Float files are linear: write the sRGB-decoded values.
    x = codes8.astype(np.float64) / 255
    linear = np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)
    _assert_same(_capture(tmp_path, model, write_photo(tmp_path / "pf.exr", linear), "oexr"), ref, 1e-4)


def test_alpha_is_dropped(tmp_path, model):
    rng = np.random.default_rng(5)
    rgb = rng.integers(0, 256, size=(20, 30, 3), dtype=np.uint8)
    alpha = rng.integers(1, 256, size=(20, 30, 1), dtype=np.uint8)
    ref = _capture(tmp_path, model, write_photo(tmp_path / "rgb.png", rgb), "o1")
    # Straight (unassociated) alpha in the file: the colour is the stored RGB.
    rgba = write_photo(tmp_path / "rgba.png", np.concatenate([rgb, alpha], axis=2),
                       attributes={"oiio:UnassociatedAlpha": 1})
    _assert_same(_capture(tmp_path, model, rgba, "o2"), ref, 2e-3)


def test_cmyk_jpeg_works(tmp_path, model):
    blocks = np.random.default_rng(6).integers(0, 256, size=(3, 4, 4), dtype=np.uint8)
    photo = tmp_path / "cmyk.jpg"
    photo.write_bytes(cmyk_jpeg(blocks))
    maps = _capture(tmp_path, model, photo, "o")
    assert maps["diffuse"].shape == (24, 32, 3)
    # Flat 8x8 blocks in, flat 8x8 blocks out (the model is per-pixel).
    d = maps["diffuse"].reshape(3, 8, 4, 8, 3)
    assert np.ptp(d, axis=(1, 3)).max() < 1e-5


def test_exif_rotated_photo_is_captured_as_displayed(tmp_path, model):
    codes = np.random.default_rng(7).integers(0, 256, size=(24, 40, 3), dtype=np.uint8)
    upright = write_photo(tmp_path / "upright.jpg", codes, attributes={"Compression": "jpeg:100"})
    rotated = write_photo(tmp_path / "rotated.jpg", codes, attributes={"Compression": "jpeg:100", "Orientation": 6})
    spec = oiio.ImageInput.open(str(rotated)).spec()
    assert spec.get_int_attribute("Orientation") == 6
    a = _capture(tmp_path, model, upright, "a")
    b = _capture(tmp_path, model, rotated, "b")
    assert b["diffuse"].shape == (40, 24, 3)
    for m in ("diffuse", "roughness", "specular"):  # colour maps rotate with the picture
        np.testing.assert_allclose(b[m], np.rot90(a[m], -1), rtol=0, atol=1e-5, err_msg=m)


def test_receptive_field_model_through_the_cli(tmp_path):
    # Whole pipeline with a 3x3 blur: a constant photo gives constant maps (no seams).
    model = blur_generator(tmp_path / "blur.onnx", 3)
    photo = write_photo(tmp_path / "flat.png", np.full((50, 70, 3), (200, 90, 30), np.uint8))
    result = invoke(str(photo), "--model", str(model), "-o", str(tmp_path / "o"), "--format", "exr32",
                    "--tile", "24", "--overlap", "8")
    assert result.exit_code == 0, result.stderr
    for m in MAP_NAMES:
        values = read_map(tmp_path / "o" / f"flat_{m}.exr", m)
        assert np.ptp(values, axis=(0, 1)).max() < 1e-5, m


def test_bad_model_in_a_subprocess_is_one_line(tmp_path, run_cli):
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(b"\x08\x07garbage" * 30)
    wrong = wrong_channels_generator(tmp_path / "wrong.onnx")
    photo = random_photo(tmp_path / "p.png")
    for model_path in (corrupt, wrong):
        proc = run_cli("capture", str(photo), "--model", str(model_path), "-o", str(tmp_path / "out"))
        assert proc.returncode == 1
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and str(model_path) in lines[0], proc.stderr
    assert not (tmp_path / "out").exists()
