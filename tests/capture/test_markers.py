"""The marker sheet: its geometry file, drawing, detection, pose, rectification and paper samples."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from surfacenet_cli import markers as mk  # noqa: E402
from surfacenet_cli.errors import InputError  # noqa: E402


def _camera(position, target=(0.0, 0.0, 0.0)):
    """Rows: the camera's x right, y down, z forward in the sheet frame (the photo's top towards +y)."""
    fwd = np.asarray(target, float) - np.asarray(position, float)
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(fwd, right), fwd])


def _photo(sheet, position, *, size=(1200, 900), fov=65.0, dpi=200, target=(0.0, 0.0, 0.0)):
    """A perspective view of the printed page (a homography of its image): linear photo, K, R, C."""
    page = mk.draw_sheet(sheet, dpi)
    w, h = size
    k = mk.intrinsics(w, h, fov_deg=fov)
    rot = _camera(position, target)
    t = -rot @ np.asarray(position, float)
    _, _, (cx, cy) = sheet.page
    per = dpi / 25.4
    # page pixel centre (c, r) <- sheet (x, y): c = (cx + x) per - 0.5, r = (cy - y) per - 0.5
    page_from_sheet = np.array([[per, 0, cx * per - 0.5], [0, -per, cy * per - 0.5], [0, 0, 1]])
    photo_from_sheet = k @ np.c_[rot[:, :2], t]
    hom = photo_from_sheet @ np.linalg.inv(page_from_sheet)
    grey = cv2.warpPerspective(page, hom, (w, h), flags=cv2.INTER_AREA, borderValue=70)
    linear = ((grey / 255.0) ** 2.2).astype(np.float32)
    return np.repeat(linear[..., None], 3, -1), k, rot, np.asarray(position, float)


def test_default_sheet_fits_both_pages_and_frames_the_window():
    for page in mk.PAGES:
        sheet = mk.default_sheet(page)
        _, (w, h), (cx, cy) = sheet.page
        corners = np.concatenate([m.corners_mm for m in sheet.markers])
        assert corners[:, 0].min() + cx > 10 and corners[:, 0].max() + cx < w - 10  # 10 mm printer margins
        assert cy - corners[:, 1].max() > 10 and cy - corners[:, 1].min() < h - 10
        half = sheet.window_mm / 2
        assert np.all(np.max(np.abs(corners), axis=1) > half + mk.PAPER_BAND_MM[1])  # markers clear of the band
        assert len({m.id for m in sheet.markers}) == len(sheet.markers) == 12


def test_sheet_json_round_trips(tmp_path):
    sheet = mk.default_sheet("Letter", "DICT_5X5_100")
    path = tmp_path / "sheet.json"
    path.write_text(json.dumps(mk.sheet_to_json(sheet)))
    back = mk.read_sheet(path)
    assert back.dictionary == "DICT_5X5_100" and back.window_mm == pytest.approx(sheet.window_mm)
    for a, b in zip(sheet.markers, back.markers, strict=True):
        assert a.id == b.id and np.allclose(a.corners_mm, b.corners_mm, atol=1e-4)


def test_a_sheet_in_another_frame_is_recentred(tmp_path):
    doc = mk.sheet_to_json(mk.default_sheet())
    shift = np.array([100.0, 50.0])
    doc["window"]["corners_mm"] = (np.array(doc["window"]["corners_mm"]) + shift).tolist()
    for m in doc["markers"]:
        m["corners_mm"] = (np.array(m["corners_mm"]) + shift).tolist()
    path = tmp_path / "sheet.json"
    path.write_text(json.dumps(doc))
    back = mk.read_sheet(path)
    assert np.allclose(back.markers[0].corners_mm, mk.default_sheet().markers[0].corners_mm, atol=1e-4)


@pytest.mark.parametrize("edit,message", [
    (lambda d: d.update(dictionary="DICT_NOPE"), "dictionary"),
    (lambda d: d.pop("window"), "window.corners_mm"),
    (lambda d: d["window"].update(corners_mm=[[0, 0], [10, 0], [10, -20], [0, -20]]), "square"),
    (lambda d: d.update(markers=[]), "markers"),
    (lambda d: d["markers"][1].update(id=d["markers"][0]["id"]), "appears twice"),
    (lambda d: d["markers"][0].update(id=500), r"markers\[0\].id"),
    (lambda d: d["markers"][2].update(corners_mm=[[0, 0]]), r"markers\[2\].corners_mm"),
])
def test_bad_sheet_files_name_the_field(tmp_path, edit, message):
    doc = mk.sheet_to_json(mk.default_sheet())
    edit(doc)
    path = tmp_path / "sheet.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=message):
        mk.read_sheet(path)


def test_the_drawn_page_shows_every_marker_where_the_geometry_says():
    sheet = mk.default_sheet()
    dpi = 150
    page = mk.draw_sheet(sheet, dpi)
    _, (w, h), (cx, cy) = sheet.page
    assert page.shape == (round(h * dpi / 25.4), round(w * dpi / 25.4))
    found, others = mk.detect_markers(((page / 255.0) ** 2.2)[..., None].repeat(3, -1), sheet)
    assert [d.id for d in found] == list(range(12)) and others == []
    per = dpi / 25.4
    for d in found:
        expected = (sheet.marker(d.id).corners_mm * [1, -1] + [cx, cy]) * per - 0.5
        assert np.abs(d.corners_px - expected).max() < 1.0  # within a pixel of the geometry


def test_intrinsics_from_the_35mm_equivalent_focal_length():
    k = mk.intrinsics(4000, 3000, focal_35mm=26.0)
    # the diagonal of 5000 px spans the 43.27 mm diagonal of the 35 mm frame
    assert k[0, 0] == pytest.approx(26.0 * 5000 / math.hypot(36, 24))
    assert (k[0, 2], k[1, 2]) == (1999.5, 1499.5)
    k = mk.intrinsics(4000, 3000, fov_deg=90.0)
    assert k[0, 0] == pytest.approx(2000.0)
    with pytest.raises(InputError):
        mk.intrinsics(100, 100, fov_deg=0.5)


@pytest.mark.parametrize("position", [(0.0, 0.0, 300.0), (60.0, -40.0, 280.0), (-90.0, 70.0, 330.0)])
def test_the_pose_is_recovered_within_a_millimetre_and_a_fifth_of_a_degree(position):
    sheet = mk.default_sheet()
    photo, k, rot, cam = _photo(sheet, position)
    found, _ = mk.detect_markers(photo, sheet)
    assert len(found) == 12
    pose = mk.solve_pose(found, sheet, k)
    assert np.linalg.norm(pose.camera_mm - cam) < 1.0
    angle = math.degrees(math.acos(np.clip((np.trace(pose.rotation.T @ rot) - 1) / 2, -1, 1)))
    assert angle < 0.2
    assert pose.rms_px < 1.0
    expected_view = math.degrees(math.acos(cam[2] / np.linalg.norm(cam)))
    assert pose.view_angle_deg == pytest.approx(expected_view, abs=0.3)


def test_the_flash_offset_is_in_the_photo_frame():
    sheet = mk.default_sheet()
    photo, k, _, cam = _photo(sheet, (0.0, 0.0, 300.0))
    pose = mk.solve_pose(mk.detect_markers(photo, sheet)[0], sheet, k)
    # straight above, photo top towards +y: X right is sheet +x, Y up is sheet +y
    flash = mk.flash_position(pose, (10.0, 5.0))
    assert np.allclose(flash - pose.camera_mm, [10.0, 5.0, 0.0], atol=0.1)


def test_too_few_markers_is_an_error_naming_the_count():
    sheet = mk.default_sheet()
    photo, k, _, _ = _photo(sheet, (0.0, 0.0, 300.0))
    found, _ = mk.detect_markers(photo, sheet)
    with pytest.raises(ValueError, match="1 markers; at least 2"):
        mk.solve_pose(found[:1], sheet, k)


def test_rectification_maps_the_window_to_the_square():
    sheet = mk.default_sheet()
    # the window is cut out: make it a ramp (dark left, bright right) to see where it lands
    photo, k, _, _ = _photo(sheet, (40.0, 30.0, 300.0))
    pose = mk.solve_pose(mk.detect_markers(photo, sheet)[0], sheet, k)
    ramp = np.linspace(0.1, 0.9, photo.shape[1], dtype=np.float32)[None, :, None] * np.ones_like(photo)
    out, seen = mk.rectify_window(ramp, pose, k, sheet, 64)
    assert out.shape == (64, 64, 3) and seen.all()
    assert out[:, 0].mean() < out[:, -1].mean()  # left stays left
    # the drawn window outline sits on the rectified border: the interior is paper (bright)
    page_view, _ = mk.rectify_window(photo, pose, k, sheet, 64)
    assert page_view[8:-8, 8:-8].mean() > 0.9


def test_paper_points_lie_in_the_white_band():
    sheet = mk.default_sheet()
    pts = mk.paper_points(sheet)
    ring = np.max(np.abs(pts), axis=1) - sheet.window_mm / 2
    assert len(pts) > 200
    assert ring.min() >= mk.PAPER_BAND_MM[0] - 1e-9 and ring.max() <= mk.PAPER_BAND_MM[1] + 1e-9
    photo, k, _, _ = _photo(sheet, (0.0, 0.0, 300.0))
    pose = mk.solve_pose(mk.detect_markers(photo, sheet)[0], sheet, k)
    values, inside = mk.sample_photo(photo, mk.project_points(pts, pose, k))
    assert inside.all() and values.min() > 0.9  # white paper, never a marker


def test_write_sheet_writes_the_page_and_its_geometry(tmp_path):
    json_path = mk.write_sheet(mk.default_sheet("A4"), tmp_path / "sheet.pdf", dpi=100)
    pdf = (tmp_path / "sheet.pdf").read_bytes()
    assert pdf.startswith(b"%PDF")
    box = [float(v) for v in pdf.split(b"/MediaBox")[1].split(b"[")[1].split(b"]")[0].split()]
    assert box[2] == pytest.approx(210 / 25.4 * 72, abs=1.0) and box[3] == pytest.approx(297 / 25.4 * 72, abs=1.0)
    assert json.loads(json_path.read_text())["format"] == mk.SHEET_FORMAT
    mk.write_sheet(mk.default_sheet("Letter"), tmp_path / "sheet.png", dpi=100)
    from PIL import Image

    with Image.open(tmp_path / "sheet.png") as im:
        assert im.size == (round(215.9 / 25.4 * 100), round(279.4 / 25.4 * 100))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary files left
