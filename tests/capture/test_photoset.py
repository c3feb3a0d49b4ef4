"""cameras.json: the rectified photo set's file, every field checked with a message naming it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from surfacenet_cli.errors import InputError
from surfacenet_cli.photoset import CLIP_LEVEL, PhotoSet, clipped_mask, read_cameras_json


def _write(folder, doc, files=("00.png", "01.png")):
    for name in files:
        (folder / name).write_bytes(b"")
    path = folder / "cameras.json"
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return path


def _good():
    return {"size_cm": 8.0, "photos": [{"file": "00.png", "camera_cm": [0, 0, 30]},
                                       {"file": "01.png", "camera_cm": [5, -2, 28], "light_cm": [6, -2, 28]}]}


def test_a_good_file_reads_with_the_light_defaulting_to_the_camera(tmp_path):
    size, entries = read_cameras_json(_write(tmp_path, _good()))
    assert size == 8.0
    assert entries[0].file == tmp_path / "00.png"
    assert entries[0].light_cm == entries[0].camera_cm == (0.0, 0.0, 30.0)
    assert entries[1].light_cm == (6.0, -2.0, 28.0)


def _edit(fn):
    doc = _good()
    fn(doc)
    return doc


@pytest.mark.parametrize("doc,message", [
    ("{not json", "not valid JSON"),
    ("[1, 2]", "JSON object"),
    (_edit(lambda d: d.pop("size_cm")), "size_cm is missing"),
    (_edit(lambda d: d.update(size_cm=-2)), "size_cm must be a positive number"),
    (_edit(lambda d: d.update(size_cm="8")), "size_cm must be a positive number"),
    (_edit(lambda d: d.update(sizecm=8)), "unknown field 'sizecm'"),
    (_edit(lambda d: d.pop("photos")), "photos is missing"),
    (_edit(lambda d: d.update(photos=[])), "photos must be a non-empty list"),
    (_edit(lambda d: d["photos"].append("02.png")), r"photos\[2\] must be an object"),
    (_edit(lambda d: d["photos"][0].pop("file")), r"photos\[0\].file must be a file name"),
    (_edit(lambda d: d["photos"][0].update(file="missing.png")), r"photos\[0\].file 'missing.png': no such file"),
    (_edit(lambda d: d["photos"][1].update(file="00.png")), r"photos\[1\].file '00.png' is listed twice"),
    (_edit(lambda d: d["photos"][0].pop("camera_cm")), r"photos\[0\].camera_cm is missing"),
    (_edit(lambda d: d["photos"][0].update(camera_cm=[0, 0])), r"photos\[0\].camera_cm must be a list of 3 numbers"),
    (_edit(lambda d: d["photos"][0].update(camera_cm=[0, "a", 3])), r"photos\[0\].camera_cm must be a list of 3"),
    (_edit(lambda d: d["photos"][1].update(light_cm=[0, 0, -5])), r"photos\[1\].light_cm has z = -5"),
    (_edit(lambda d: d["photos"][0].update(camera=[0, 0, 3])), r"photos\[0\] has unknown field 'camera'"),
])
def test_bad_fields_are_named(tmp_path, doc, message):
    path = _write(tmp_path, doc)
    with pytest.raises(InputError, match=message) as info:
        read_cameras_json(path)
    assert str(path) in str(info.value)


def test_a_missing_file_is_named(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_cameras_json(tmp_path / "cameras.json")


def test_clipped_pixels_and_the_frontal_photo():
    photo = np.full((4, 4, 3), 0.5, np.float32)
    photo[0, 0, 1] = CLIP_LEVEL
    assert clipped_mask(photo).sum() == 1 and clipped_mask(photo)[0, 0]
    cams = np.array([[10.0, 0, 20], [1.0, 1.0, 30], [0, -8, 25]])
    s = PhotoSet(("a", "b", "c"), (photo,) * 3, (np.ones((4, 4), bool),) * 3, cams, cams, 8.0)
    assert s.frontal_index() == 1
    assert s.patch_scale() == pytest.approx(0.25)
