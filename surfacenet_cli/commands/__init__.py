"""One module per ``surfacenet`` subcommand; :mod:`surfacenet_cli.cli` imports them lazily."""

from __future__ import annotations

import importlib
from types import ModuleType

import click

__all__ = ["import_training"]


def import_training(module: str, command: str) -> ModuleType:
    """Import ``surfacenet_cli.training.<module>`` for ``surfacenet <command>``.

    Raises:
        click.ClickException: torch (the ``[train]`` extra) is not installed, naming the extra.
    """
    try:
        return importlib.import_module(f"surfacenet_cli.training.{module}")
    except ModuleNotFoundError as exc:
        if exc.name in ("torch", "pytorch_msssim"):
            raise click.ClickException(
                f"'surfacenet {command}' needs PyTorch: pip install 'surfacenet[train]'"
            ) from None
        raise
