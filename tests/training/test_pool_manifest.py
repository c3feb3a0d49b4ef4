"""The committed manifest of the real-material pool (configs/pool-manifest.json) and, when it is
built, data/pool/ itself (make data)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from surfacenet_cli.training import pool
from surfacenet_cli.training.materials import find_materials, load_material

REPO = Path(__file__).resolve().parents[2]
MANIFEST = REPO / "configs" / "pool-manifest.json"


# ---------------------------------------------------------------------------------- manifest


def _manifest() -> dict:
    if not MANIFEST.is_file():
        pytest.fail(f"{MANIFEST} is missing: rebuild it with make data")
    return json.loads(MANIFEST.read_text())


def test_manifest_has_at_least_500_distinct_allowed_materials():
    doc = _manifest()
    entries = doc["materials"]
    ids = [e["id"] for e in entries]
    assert len(ids) == len(set(ids)) == doc["count"]
    assert len(ids) >= 500
    for e in entries:
        assert pool.licence_allowed(e["licence"]), e["id"]
        assert e["roughness_source"], e["id"]
        assert e["original_files"]["normal"] and e["original_files"]["basecolor"], e["id"]
        assert e["source"]["debian_package"] and e["source"]["version"], e["id"]
    hashes = [(int(e["phash"]["basecolor"], 16), int(e["phash"]["normal"], 16)) for e in entries]
    assert pool.find_duplicates(hashes) == {}


def test_manifest_keeps_the_validation_split_and_des19_out():
    doc = _manifest()
    split = json.loads((REPO / "configs" / "split.json").read_text())
    held_out = {n.lower() for names in split["validation"].values() for n in names}
    for e in doc["materials"]:
        name = e["id"].split("__", 1)[1]
        assert name not in held_out and e["id"].lower() not in held_out, e["id"]
        assert "des19" not in json.dumps(e["original_files"]).lower(), e["id"]


def test_built_pool_matches_the_manifest():
    root = REPO / "data" / "pool"
    if not root.is_dir():
        pytest.skip("data/pool is not built (make data)")
    doc = _manifest()
    folders = sorted(f"{family.name}/{p.name}" for family in root.iterdir() if family.is_dir()
                     for p in family.iterdir() if p.is_dir())
    assert folders == sorted(e["folder"] for e in doc["materials"])
    for family in {e["family"] for e in doc["materials"]}:
        assert len(find_materials(root / family)) == sum(e["family"] == family for e in doc["materials"])
    for entry in doc["materials"][:: max(1, len(doc["materials"]) // 8)]:
        m = load_material(root / entry["folder"])
        assert max(m.size) <= pool.MAX_SIDE
        assert float(m.maps["normal"][..., 2].mean()) == pytest.approx(entry["checks"]["mean_z"], abs=0.02)
