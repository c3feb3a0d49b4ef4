"""A batch killed with SIGKILL mid-write leaves nothing behind after the next run (issue 14, part 6).

The kill is made deterministic from the outside of the library: a ``sitecustomize.py`` on the
child's PYTHONPATH wraps ``os.replace`` and sends the process SIGKILL when a rename onto a chosen
name is about to happen, i.e. while hidden temporary files of that photo exist. No code path of
the package knows about it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import random_photo

from surfacenet_cli.conventions import MAP_NAMES
from surfacenet_cli.io import read_map, temp_path

KILLER = '''
import os, signal
_kill_at = os.environ.get("KILL_AT_RENAME_ONTO")
if _kill_at:
    _replace = os.replace

    def _replace_or_die(src, dst, *args, **kwargs):
        if os.path.basename(os.fspath(dst)).startswith(_kill_at):
            os.kill(os.getpid(), signal.SIGKILL)
        return _replace(src, dst, *args, **kwargs)

    os.replace = _replace_or_die
'''

PHOTOS = [f"p{i:02d}" for i in range(5)]


def _capture(photos: Path, out: Path, *args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    full = {k: v for k, v in os.environ.items() if k != "SURFACENET_MODEL"}
    full.update(env or {})
    return subprocess.run([sys.executable, "-m", "surfacenet_cli", "capture", str(photos), "-o", str(out),
                           "--json", "--threads", "1", *args],
                          capture_output=True, text=True, env=full, timeout=120)


@pytest.fixture(scope="module")
def batch(tmp_path_factory, model):
    """Five photos and the maps of an uninterrupted run over them."""
    base = tmp_path_factory.mktemp("batch")
    photos = base / "photos"
    photos.mkdir()
    for i, stem in enumerate(PHOTOS):
        random_photo(photos / f"{stem}.png", height=96, width=128, seed=i)
    reference = base / "reference"
    proc = _capture(photos, reference, "--model", str(model))
    assert proc.returncode == 0, proc.stderr
    return photos, reference


@pytest.mark.parametrize("kill_at, leftovers, skip_existing", [
    # p02's four maps written to their partial names, diffuse already renamed into place.
    ("p02_normal.png", [".p02_normal.png.partial-", ".p02_roughness.png.partial-",
                        ".p02_specular.png.partial-"], True),
    # Inside the atomic write of p02's roughness map: its temporary file and the two maps before it.
    (".p02_roughness.png.partial-", ["..p02_roughness.png.partial-", ".p02_diffuse.png.partial-",
                                     ".p02_normal.png.partial-"], False),
])
def test_rerun_after_sigkill_leaves_no_partial_files(tmp_path, batch, model, kill_at, leftovers, skip_existing):
    photos, reference = batch
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(KILLER)
    out = tmp_path / "out"
    pythonpath = os.pathsep.join(p for p in (str(site), os.environ.get("PYTHONPATH")) if p)

    killed = _capture(photos, out, "--model", str(model), env={"PYTHONPATH": pythonpath, "KILL_AT_RENAME_ONTO": kill_at})
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    hidden = sorted(p.name for p in out.iterdir() if p.name.startswith("."))
    assert len(hidden) == len(leftovers), hidden
    assert all(h.startswith(want) for h, want in zip(hidden, leftovers, strict=True)), hidden
    # A temporary file of a live writer (this test process) must survive the rerun.
    live = Path(temp_path(out / "p99_diffuse.png", "partial"))
    live.write_bytes(b"\x89PNG being written")

    args = ["--model", str(model)] + (["--skip-existing"] if skip_existing else [])
    rerun = _capture(photos, out, *args)
    assert rerun.returncode == 0, rerun.stderr
    assert f"removed {len(leftovers)} partial file(s) left by an interrupted run" in rerun.stderr
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == [live.name]
    statuses = {Path(r["input"]).stem: r["status"] for r in map(json.loads, rerun.stdout.splitlines())}
    # p00 and p01 were complete; p02 had only some maps (or none), so it is recomputed.
    expected = {stem: "skipped" if skip_existing and stem in ("p00", "p01") else "ok" for stem in PHOTOS}
    assert statuses == expected
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == \
        sorted(f"{stem}_{name}.png" for stem in PHOTOS for name in MAP_NAMES)
    for stem in PHOTOS:
        for name in MAP_NAMES:
            got = read_map(out / f"{stem}_{name}.png", name)
            assert np.array_equal(got, read_map(reference / f"{stem}_{name}.png", name)), f"{stem}_{name}"
