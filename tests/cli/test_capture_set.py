"""``surfacenet capture-set`` and ``surfacenet marker-sheet`` end to end, on photo sets rendered here."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

torch = pytest.importorskip("torch")
pytest.importorskip("cv2")

from PIL import Image  # noqa: E402

from surfacenet_cli import view as view_module  # noqa: E402
from surfacenet_cli.cli import main  # noqa: E402
from surfacenet_cli.fitting import sheet_photos as sp  # noqa: E402
from surfacenet_cli.fitting import synthetic as S  # noqa: E402
from surfacenet_cli.markers import default_sheet  # noqa: E402

SIZE = (480, 360)


def _material(n: int = 96) -> torch.Tensor:
    y, x = torch.meshgrid(torch.linspace(-1, 1, n), torch.linspace(-1, 1, n), indexing="ij")
    maps = torch.zeros(1, 10, n, n)
    maps[0, 0] = 0.45 + 0.2 * torch.sin(5 * x)
    maps[0, 1] = 0.35 + 0.1 * torch.cos(4 * y)
    maps[0, 2] = 0.25
    maps[0, 5] = 1.0
    maps[0, 6] = 0.45
    maps[0, 7:10] = 0.04
    return maps


def _save(path: Path, photo: np.ndarray) -> None:
    Image.fromarray(np.round(np.clip(photo, 0, 1) * 255).astype(np.uint8)).save(path)


@pytest.fixture(scope="module")
def sheet_set(tmp_path_factory):
    """Four photos of the default sheet (480x360, 65°), and where the cameras were (mm)."""
    folder = tmp_path_factory.mktemp("sheet_set")
    sheet = default_sheet()
    cams = sp.draw_phone_cameras(4, rng=np.random.default_rng(7), width=SIZE[0], height=SIZE[1],
                                 flash_offset_mm=(8.0, 0.0), height_mm=(300.0, 340.0), tilt=0.3)
    maps = _material()
    for i, c in enumerate(cams):
        d = np.linalg.norm(c.camera_mm) / 60.0
        photo = sp.shoot_sheet(maps, sheet, c, gain=0.8 * math.pi * d * d / 0.85, supersample=1,
                               generator=torch.Generator().manual_seed(i))
        _save(folder / f"{i:02d}.png", photo)
    return folder, cams


def _run(*args):
    return CliRunner().invoke(main, list(map(str, args)), catch_exceptions=False)


def test_a_marker_set_gives_maps_and_a_fit_record(sheet_set, tmp_path):
    folder, cams = sheet_set
    out = tmp_path / "out"
    result = _run("capture-set", folder, "-o", out, "--fov", 65, "--flash-offset", "8,0", "--workflow",
                  "metal-rough", "--material", "gltf", "--json")
    assert result.exit_code == 0, result.output
    name = folder.name
    for suffix in ("_basecolor.png", "_metallic.png", "_roughness.png", "_normal.png", "_orm.png", ".gltf",
                   ".fit.json"):
        assert (out / f"{name}{suffix}").is_file(), suffix
    fit = json.loads((out / f"{name}.fit.json").read_text())
    assert fit["geometry"] == "marker-sheet" and fit["size_cm"] == pytest.approx(12.0)
    assert len(fit["photos"]) == 4 and not any(p["excluded"] for p in fit["photos"])
    for p, c in zip(fit["photos"], cams, strict=True):
        assert np.linalg.norm(np.array(p["camera_cm"]) * 10 - c.camera_mm) < 3.0  # mm
        assert np.linalg.norm(np.array(p["light_cm"]) * 10 - c.flash_mm()) < 5.0
        assert (out / p["file"]).resolve() == (folder / Path(p["file"]).name).resolve()
        assert p["rmse"] < p["rmse_start"]
    record = json.loads(result.stdout.strip().splitlines()[-1])
    assert record["status"] == "ok" and record["outputs"]["fit"].endswith(".fit.json")
    assert not [p for p in out.iterdir() if p.name.startswith(".")]
    # surfacenet view reads the set: every photo, from its fitted camera, at the fitted flash's level
    # (a white facing the flash renders as exposure * power / (pi d^2): about the paper's photo value).
    material = view_module.resolve_material(out / name)
    assert [p.name for p in material.photos] == [Path(p["file"]).name for p in fit["photos"]]
    for p, v in zip(fit["photos"], material.photos, strict=True):
        assert v.camera == pytest.approx(tuple(c / 12.0 for c in p["camera_cm"]))
        d2 = sum(c * c for c in p["light_cm"])
        assert v.exposure == pytest.approx(p["exposure"] * fit["light"]["power_cm2"] / (math.pi * d2))
        assert 0.3 < v.exposure < 3.0


def test_a_photo_without_the_sheet_is_left_out_and_said_so(sheet_set, tmp_path):
    folder, _ = sheet_set
    photos = sorted(folder.glob("*.png"))
    blank = tmp_path / "blank.png"
    _save(blank, np.full((SIZE[1], SIZE[0], 3), 0.4))
    result = _run("capture-set", *photos[:3], blank, "-o", tmp_path / "out", "--fov", 65, "--name", "m", "-q")
    assert result.exit_code == 0, result.output
    assert "blank.png: left out: 0 of the sheet's 12 markers found" in result.stderr
    fit = json.loads((tmp_path / "out" / "m.fit.json").read_text())
    left = [p for p in fit["photos"] if p["excluded"]]
    assert [Path(p["file"]).name for p in left] == ["blank.png"] and "markers found" in left[0]["reason"]


def _shoot(maps: torch.Tensor, camera, path: Path, seed: int) -> None:
    d = np.linalg.norm(camera.camera_mm) / 60.0
    _save(path, sp.shoot_sheet(maps, default_sheet(), camera, gain=0.8 * math.pi * d * d / 0.85, supersample=1,
                               generator=torch.Generator().manual_seed(seed)))


def test_a_steep_photo_is_left_out_and_said_so(sheet_set, tmp_path):
    folder, _ = sheet_set
    h = 330.0
    cam = np.array([0.0, -h * math.tan(math.radians(52.0)), h])  # 52° from straight above
    _shoot(_material(), sp.PhoneCamera(sp.look_at(cam, np.zeros(3)), cam, (8.0, 0.0), *SIZE, 65.0),
           tmp_path / "steep.png", 9)
    result = _run("capture-set", *sorted(folder.glob("*.png"))[:3], tmp_path / "steep.png", "-o", tmp_path / "out",
                  "--fov", 65, "--name", "m", "-q")
    assert result.exit_code == 0, result.output
    found = re.search(r"steep\.png: left out: shot at (\d+)° from straight above; at most 45°", result.stderr)
    assert found and abs(int(found.group(1)) - 52) <= 2, result.stderr  # the pose's angle, within its error
    fit = json.loads((tmp_path / "out" / "m.fit.json").read_text())
    assert [Path(p["file"]).name for p in fit["photos"] if p["excluded"]] == ["steep.png"]


def test_a_photo_far_off_the_others_is_left_out_by_its_residual(sheet_set, tmp_path):
    # The material moved under the sheet between photos: its residual is far above the others'.
    folder, cams = sheet_set
    _shoot(torch.roll(_material(), shifts=(23, 31), dims=(-2, -1)), cams[3], tmp_path / "moved.png", 3)
    result = _run("capture-set", *sorted(folder.glob("*.png"))[:3], tmp_path / "moved.png", "-o", tmp_path / "out",
                  "--fov", 65, "--name", "m", "--json")
    assert result.exit_code == 0, result.output
    assert "left out: moved.png (re-render residual far above the other photos'" in result.stderr
    fit = json.loads((tmp_path / "out" / "m.fit.json").read_text())
    rows = {Path(p["file"]).name: p for p in fit["photos"]}
    assert rows["moved.png"]["excluded"] and "residual far above" in rows["moved.png"]["reason"]
    kept = [p["rmse"] for name, p in rows.items() if name != "moved.png"]
    assert not any(p["excluded"] for name, p in rows.items() if name != "moved.png")
    # Its residual (with its own best gain) is in the record, and says why: several times the others'.
    assert rows["moved.png"]["rmse"] > 3 * max(kept)


def test_no_usable_photo_is_exit_1_naming_each(tmp_path):
    for i in range(2):
        _save(tmp_path / f"b{i}.png", np.full((120, 160, 3), 0.3 + 0.1 * i))
    result = _run("capture-set", tmp_path / "b0.png", tmp_path / "b1.png", "-o", tmp_path / "out")
    assert result.exit_code == 1
    line = result.stderr.strip().splitlines()[-1]
    assert line.startswith("error:") and "b0.png" in line and "b1.png" in line and "markers" in line
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


def test_photos_of_different_sizes_are_refused(sheet_set, tmp_path):
    folder, _ = sheet_set
    other = tmp_path / "small.png"
    _save(other, np.full((100, 200, 3), 0.5))
    result = _run("capture-set", sorted(folder.glob("*.png"))[0], other, "-o", tmp_path / "out")
    assert result.exit_code == 1
    assert "small.png: 200x100 pixels" in result.stderr and "one camera at one size and orientation" in result.stderr


@pytest.fixture(scope="module")
def rectified_set(tmp_path_factory):
    """Five photos rectified to an 8 cm window, with cameras.json."""
    folder = tmp_path_factory.mktemp("rect_set")
    g = torch.Generator().manual_seed(3)
    poses = S.draw_poses(5, generator=g)
    photos, _ = S.shoot_rectified(_material(64), poses, generator=g)
    half = 4.0
    entries = []
    for i in range(5):
        _save(folder / f"{i}.png", photos[i].permute(1, 2, 0).numpy())
        entries.append({"file": f"{i}.png", "camera_cm": (poses.cameras[i] * half).tolist(),
                        "light_cm": (poses.lights[i] * half).tolist()})
    (folder / "cameras.json").write_text(json.dumps({"size_cm": 8.0, "photos": entries}))
    return folder


def test_a_rectified_set_with_cameras_json(rectified_set, tmp_path):
    result = _run("capture-set", rectified_set, "-o", tmp_path / "out", "--format", "exr", "-q")
    assert result.exit_code == 0, result.output
    fit = json.loads((tmp_path / "out" / f"{rectified_set.name}.fit.json").read_text())
    assert fit["geometry"] == "cameras.json" and fit["resolution"] == [64, 64] and fit["paper_albedo"] is None
    assert fit["fit"]["rmse"] < 0.5 * fit["fit"]["rmse_start"]
    assert (tmp_path / "out" / f"{rectified_set.name}_normal.exr").is_file()


def test_a_bad_cameras_json_names_the_field(rectified_set, tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    for p in rectified_set.glob("*.png"):
        (bad / p.name).write_bytes(p.read_bytes())
    doc = json.loads((rectified_set / "cameras.json").read_text())
    doc["photos"][3]["camera_cm"] = [1, 2]
    (bad / "cameras.json").write_text(json.dumps(doc))
    result = _run("capture-set", bad, "-o", tmp_path / "out")
    assert result.exit_code == 1
    assert "cameras.json: photos[3].camera_cm must be a list of 3 numbers" in result.stderr
    assert "Traceback" not in result.output


def test_marker_sheet_writes_a_pdf_and_its_geometry(tmp_path):
    result = _run("marker-sheet", "-o", tmp_path / "sheet.pdf", "--page", "Letter", "--dpi", 100)
    assert result.exit_code == 0, result.output
    assert (tmp_path / "sheet.pdf").read_bytes().startswith(b"%PDF")
    doc = json.loads((tmp_path / "sheet.json").read_text())
    assert doc["page"]["name"] == "Letter" and len(doc["markers"]) == 12
    result = _run("marker-sheet", "-o", tmp_path / "s.png", "--dictionary", "DICT_NOPE")
    assert result.exit_code == 2 and "unknown dictionary" in result.output


def test_capture_set_without_torch_names_the_extra(run_cli, tmp_path):
    blocker = tmp_path / "site"
    blocker.mkdir()
    (blocker / "sitecustomize.py").write_text(
        "import sys\nclass _Block:\n    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'torch' or name.startswith('torch.'):\n"
        "            raise ImportError('No module named ' + repr(name), name=name)\n"
        "sys.meta_path.insert(0, _Block())\n")
    photo = tmp_path / "p.png"
    _save(photo, np.full((64, 64, 3), 0.5))
    proc = run_cli("capture-set", str(photo), "-o", str(tmp_path / "out"), env={"PYTHONPATH": str(blocker)})
    assert proc.returncode == 1
    assert "pip install 'surfacenet[fit]'" in proc.stderr and "Traceback" not in proc.stderr


def test_refine_follows_a_flash_photo(tmp_path):
    """--refine on a rendered flash photo: its re-render error drops; a photo without a flash is refused, the
    rest of the batch goes on."""
    g = torch.Generator().manual_seed(5)
    poses = S.Poses(torch.tensor([[0.2, -0.1, 3.0]]), torch.tensor([[0.2, -0.1, 3.0]]))
    plain = _material(96)
    plain[:, 0:3] = torch.tensor([0.5, 0.35, 0.25]).view(1, 3, 1, 1)  # a painted board: the falloff shows the flash
    photos, _ = S.shoot_rectified(plain, poses, generator=g)
    _save(tmp_path / "flash.png", photos[0].permute(1, 2, 0).numpy())
    _save(tmp_path / "flat.png", np.full((96, 96, 3), 0.45))
    result = _run("capture", tmp_path / "flash.png", tmp_path / "flat.png", "-o", tmp_path / "out", "--refine", "--json",
                  "-q")
    assert result.exit_code == 1
    records = {Path(r["input"]).name: r for r in map(json.loads, result.stdout.strip().splitlines())}
    ok = records["flash.png"]
    assert ok["status"] == "ok" and ok["refine"]["flash_from"] == "estimate"
    assert ok["refine"]["rmse"] < 0.5 * ok["refine"]["rmse_start"]
    assert (tmp_path / "out" / "flash_diffuse.png").is_file()
    bad = records["flat.png"]
    assert bad["status"] == "error" and "--refine needs a photo taken with the flash on" in bad["error"]
    assert not (tmp_path / "out" / "flat_diffuse.png").exists()


def test_refine_of_a_marker_sheet_photo_is_a_one_photo_set(sheet_set, tmp_path):
    folder, _ = sheet_set
    photo = sorted(folder.glob("*.png"))[0]
    result = _run("capture", photo, "-o", tmp_path / "out", "--refine", "--json", "-q")
    assert result.exit_code == 0, result.output
    record = json.loads(result.stdout.strip().splitlines()[-1])
    assert record["refine"]["flash_from"] == "marker-sheet"
    fit = json.loads((tmp_path / "out" / f"{photo.stem}.fit.json").read_text())
    assert len(fit["photos"]) == 1 and fit["geometry"] == "marker-sheet"
    assert (tmp_path / "out" / f"{photo.stem}_normal.png").is_file()


def test_refine_without_torch_names_the_extra(run_cli, tmp_path):
    blocker = tmp_path / "site"
    blocker.mkdir()
    (blocker / "sitecustomize.py").write_text(
        "import sys\nclass _Block:\n    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'torch' or name.startswith('torch.'):\n"
        "            raise ImportError('No module named ' + repr(name), name=name)\n"
        "sys.meta_path.insert(0, _Block())\n")
    photo = tmp_path / "p.png"
    _save(photo, np.full((64, 64, 3), 0.5))
    proc = run_cli("capture", str(photo), "-o", str(tmp_path / "out"), "--refine", env={"PYTHONPATH": str(blocker)})
    assert proc.returncode == 1
    assert "pip install 'surfacenet[fit]'" in proc.stderr and "Traceback" not in proc.stderr
