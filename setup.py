"""Build hook: the shipped model travels inside the package.

All metadata lives in ``setup.cfg``; this file only adds one build step. ``models/`` stays the
model's home in the repository (one committed copy); building a wheel (``pip wheel .``,
``python -m build``) or a non-editable ``pip install .`` copies ``models/*.onnx`` and their
model cards ``models/*.md`` into the package as ``surfacenet_cli/models/``, where
:func:`surfacenet_cli.session.default_model_path` looks first. ``models/checkpoints/`` (training
state, torch) is not shipped. Editable installs copy nothing: they resolve the model from the
checkout's ``models/``.

The same step copies the three.js bundle of ``surfacenet view`` (``tools/viewer/dist/three.iife.js``,
built by ``make install``: ``npm ci`` and ``npm run build`` in ``tools/viewer``) into
``surfacenet_cli/viewer/``, where :func:`surfacenet_cli.view.find_three_bundle` looks first. Without
it the wheel builds all the same (a warning says so) and ``surfacenet view`` says how to get it.
"""

from __future__ import annotations

import glob
import os

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.errors import FileError

MODEL_SOURCE = "models"
MODEL_PACKAGE_DIR = os.path.join("surfacenet_cli", "models")
DEFAULT_MODEL = "surfacenet-compact.onnx"  # = surfacenet_cli.session.DEFAULT_MODEL_NAME


VIEWER_BUNDLE = os.path.join("tools", "viewer", "dist", "three.iife.js")  # = surfacenet_cli.view.BUNDLE_NAME
VIEWER_PACKAGE_DIR = os.path.join("surfacenet_cli", "viewer")


def _viewer_bundle() -> list[str]:
    here = os.path.dirname(os.path.abspath(__file__))
    path = os.path.join(here, VIEWER_BUNDLE)
    return [path] if os.path.isfile(path) else []


def _model_files() -> list[str]:
    here = os.path.dirname(os.path.abspath(__file__))
    files = sorted(glob.glob(os.path.join(here, MODEL_SOURCE, "*.onnx")) +
                   glob.glob(os.path.join(here, MODEL_SOURCE, "*.md")))
    if not any(os.path.basename(f) == DEFAULT_MODEL for f in files):
        # A package without its default model is the failure this step exists to prevent.
        raise FileError(f"{os.path.join(MODEL_SOURCE, DEFAULT_MODEL)} is missing: the package must ship it")
    return files


class BuildPyWithModel(build_py):
    """``build_py`` that also copies the shipped model(s) into ``<build_lib>/surfacenet_cli/models/``."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return
        target = os.path.join(self.build_lib, MODEL_PACKAGE_DIR)
        self.mkpath(target)
        for source in _model_files():
            self.copy_file(source, os.path.join(target, os.path.basename(source)))
        bundle = _viewer_bundle()
        if not bundle:
            self.warn(f"{VIEWER_BUNDLE} is missing (make install builds it): the package's "
                      "'surfacenet view' will say how to get it")
        for source in bundle:
            self.copy_file(source, os.path.join(self.build_lib, VIEWER_PACKAGE_DIR, os.path.basename(source)))

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        outputs = super().get_outputs(include_bytecode)
        if getattr(self, "editable_mode", False):
            return outputs
        target = os.path.join(self.build_lib, MODEL_PACKAGE_DIR)
        return (outputs + [os.path.join(target, os.path.basename(f)) for f in _model_files()]
                + [os.path.join(self.build_lib, VIEWER_PACKAGE_DIR, os.path.basename(f)) for f in _viewer_bundle()])


setup(cmdclass={"build_py": BuildPyWithModel})
