"""Typed errors raised by the library; the CLI turns them into one-line messages.

Library code never prints or exits: it raises one of these, whose ``str()`` is the whole
message a user sees (it names the file and the problem).
"""

from __future__ import annotations

__all__ = [
    "SurfaceNetError",
    "InputError",
    "ImageReadError",
    "ImageWriteError",
    "ModelError",
    "DatasetError",
    "ToolMissingError",
]


class SurfaceNetError(Exception):
    """Base class of every error the CLI reports without a traceback."""


class InputError(SurfaceNetError):
    """A path given by the user is missing, empty or otherwise unusable."""


class ImageReadError(SurfaceNetError):
    """An image file cannot be read (corrupt, truncated, unsupported, too large...)."""


class ImageWriteError(SurfaceNetError):
    """An output file cannot be written."""


class ModelError(SurfaceNetError):
    """A model file is missing, corrupt, or does not honour the SurfaceNet contract."""


class DatasetError(SurfaceNetError):
    """A training/evaluation dataset has nothing usable or is malformed."""


class ToolMissingError(SurfaceNetError):
    """A tool or bundled file a command needs is not installed; the message says how to get it."""
