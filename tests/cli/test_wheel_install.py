"""A wheel of the package carries the default model (issue 14, part 1).

The wheel is built (offline: ``pip wheel --no-deps --no-build-isolation --no-index``) from a copy
of the build inputs, so the checkout gets no ``build/`` or ``egg-info``, and installed without
its dependencies into a fresh venv. The dependencies come from the interpreter running the tests:
a ``.pth`` line in the venv adds that interpreter's site-packages *after* the venv's own, as a
plain path, so its ``.pth`` hooks (an editable install of this project among them) do not run and
cannot shadow the installed package. Everything then runs from a folder outside the checkout
with ``PYTHONPATH`` and ``SURFACENET_MODEL`` unset.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import site
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from cli_helpers import TORCH_BLOCKER, random_photo

from surfacenet_cli.conventions import MAP_NAMES
from surfacenet_cli.io import read_map, read_metadata

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "models" / "surfacenet-compact.onnx"
BUILD_INPUTS = ("setup.py", "setup.cfg", "pyproject.toml", "MANIFEST.in", "README.md")
VIEWER_BUNDLE = ROOT / "tools" / "viewer" / "dist" / "three.iife.js"


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _clean_env(**extra: str) -> dict[str, str]:
    # PYTHONPATH would put the checkout (and an egg-info an in-tree build left there, which pip
    # takes for an installed surfacenet) in front of the venv.
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "SURFACENET_MODEL")}
    env.update(extra)
    return env


def _run(args: list[str], **kwargs) -> subprocess.CompletedProcess:
    kwargs.setdefault("env", _clean_env())
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300, **kwargs)
    assert proc.returncode == 0, f"{' '.join(map(str, args))}\n{proc.stdout}\n{proc.stderr}"
    return proc


class Installed:
    """The built wheel and the venv it is installed in."""

    def __init__(self, wheel: Path, venv: Path, elsewhere: Path):
        self.wheel, self.venv, self.elsewhere = wheel, venv, elsewhere
        self.python = venv / "bin" / "python"
        self.surfacenet = venv / "bin" / "surfacenet"


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Installed:
    base = tmp_path_factory.mktemp("wheel")
    source = base / "source"
    source.mkdir()
    for name in BUILD_INPUTS:
        shutil.copy2(ROOT / name, source / name)
    shutil.copytree(ROOT / "surfacenet_cli", source / "surfacenet_cli",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    # The whole models/ folder, checkpoints included: the build must pick the shipped files only.
    shutil.copytree(ROOT / "models", source / "models")
    if VIEWER_BUNDLE.is_file():  # surfacenet view's three.js bundle (make install builds it)
        (source / "tools" / "viewer" / "dist").mkdir(parents=True)
        shutil.copy2(VIEWER_BUNDLE, source / "tools" / "viewer" / "dist" / VIEWER_BUNDLE.name)

    dist = base / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
          "--quiet", "-w", str(dist), str(source)])
    (wheel,) = dist.glob("surfacenet-*.whl")

    venv = base / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
    python = venv / "bin" / "python"
    _run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-index",
          "--quiet", str(wheel)])
    venv_site = Path(_run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"])
                     .stdout.strip())
    deps = [p for p in [*site.getsitepackages(), site.getusersitepackages()] if Path(p).is_dir()]
    (venv_site / "zz_test_dependencies.pth").write_text("".join(f"{p}\n" for p in deps))

    elsewhere = base / "elsewhere"
    elsewhere.mkdir()
    return Installed(wheel, venv, elsewhere)


def test_wheel_ships_the_default_model_and_not_the_checkpoint(installed):
    with zipfile.ZipFile(installed.wheel) as whl:
        names = whl.namelist()
        shipped = whl.read("surfacenet_cli/models/surfacenet-compact.onnx")
        card = whl.read("surfacenet_cli/models/surfacenet-compact.md")
    assert _sha256(shipped) == _sha256(MODEL.read_bytes())
    assert card == MODEL.with_suffix(".md").read_bytes()
    assert not [n for n in names if n.endswith(".pt") or "checkpoints" in n]
    assert not [n for n in names if n.startswith("models/")]  # inside the package, not top level


def test_installed_default_model_resolves_and_loads(installed):
    probe = (
        "import json, surfacenet_cli\n"
        "from surfacenet_cli.session import resolve_model_path, load_generator\n"
        "path, source = resolve_model_path(None)\n"
        "g = load_generator(path, threads=1)\n"
        "print(json.dumps({'package': surfacenet_cli.__file__, 'path': str(path), 'source': source,\n"
        "                  'sha256': g.sha256, 'name': g.name}))\n"
    )
    doc = json.loads(_run([str(installed.python), "-c", probe], cwd=installed.elsewhere, env=_clean_env()).stdout)
    venv = str(installed.venv.resolve())
    assert doc["package"].startswith(venv)
    assert doc["path"].startswith(venv) and doc["path"].endswith("surfacenet_cli/models/surfacenet-compact.onnx")
    assert doc["source"] == "default model"
    assert doc["sha256"] == _sha256(MODEL.read_bytes())


def test_installed_capture_works_from_another_folder_without_torch(installed, tmp_path):
    work = installed.elsewhere / "capture"
    work.mkdir()
    random_photo(work / "photo.png", height=48, width=64)
    site_dir = tmp_path / "site"
    site_dir.mkdir()
    (site_dir / "sitecustomize.py").write_text(TORCH_BLOCKER)
    report = tmp_path / "report.json"
    proc = subprocess.run([str(installed.surfacenet), "capture", "photo.png", "--json", "--threads", "1"],
                          cwd=work, env=_clean_env(PYTHONPATH=str(site_dir), NO_TORCH_REPORT=str(report)),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["status"] == "ok"
    result = json.loads(report.read_text())
    assert result["loaded"] == [] and result["attempts"] == []
    assert result["package"].startswith(str(installed.venv.resolve()))
    for name in MAP_NAMES:
        out = work / f"photo_{name}.png"
        assert read_map(out, name).shape[:2] == (48, 64)
        assert read_metadata(out)["surfacenet:model_sha256"] == _sha256(MODEL.read_bytes())


def test_model_flag_and_env_var_override_the_installed_model(installed, model, tmp_path):
    photo = random_photo(tmp_path / "p.png")
    local = _sha256(model.read_bytes())
    for args, extra in ((["--model", str(model)], {}), ([], {"SURFACENET_MODEL": str(model)})):
        out = tmp_path / f"out{len(args)}"
        _run([str(installed.surfacenet), "capture", str(photo), "-o", str(out), "--quiet", *args],
             cwd=installed.elsewhere, env=_clean_env(**extra))
        assert read_metadata(out / "p_normal.png")["surfacenet:model_sha256"] == local


def test_wheel_carries_the_view_page_and_view_works_from_another_folder(installed):
    with zipfile.ZipFile(installed.wheel) as whl:
        names = set(whl.namelist())
        assert {f"surfacenet_cli/viewer/{n}" for n in ("page.html", "viewer.js", "viewer.css")} <= names
        if not VIEWER_BUNDLE.is_file():
            pytest.skip("tools/viewer/dist/three.iife.js is not built (make install): the wheel has no bundle")
        assert whl.read("surfacenet_cli/viewer/three.iife.js") == VIEWER_BUNDLE.read_bytes()
    work = installed.elsewhere / "view"
    work.mkdir()
    random_photo(work / "photo.png", height=48, width=64)
    _run([str(installed.surfacenet), "capture", "photo.png", "--workflow", "metal-rough", "--material", "gltf",
          "--quiet", "--threads", "1"], cwd=work)
    proc = _run([str(installed.surfacenet), "view", "photo"], cwd=work)
    assert proc.stderr.strip() == "wrote photo.view.html"
    page = (work / "photo.view.html").read_text(encoding="utf-8")
    assert VIEWER_BUNDLE.read_text(encoding="utf-8").replace("</", "<\\/")[:2000] in page
