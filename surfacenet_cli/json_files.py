"""Reading a user's JSON file (sheet.json, cameras.json, fit.json, a training config) with one-line errors."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from .errors import InputError

__all__ = ["read_json"]


def read_json(path: str | os.PathLike, what: str = "the file") -> Any:
    """The parsed contents of ``path`` (UTF-8 JSON).

    Raises:
        InputError: the file is missing, unreadable or not JSON; one line naming the file and,
            for bad JSON, the line and column.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read {what} ({getattr(exc, 'strerror', None) or exc})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from None
