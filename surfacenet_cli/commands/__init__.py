"""One module per ``surfacenet`` subcommand; :mod:`surfacenet_cli.cli` imports them lazily."""

from __future__ import annotations

import importlib
from types import ModuleType

import click

__all__ = ["import_for_command", "import_training"]


def import_for_command(module: str, command: str) -> ModuleType:
    """Import ``module`` for ``surfacenet <command>``.

    Raises:
        click.ClickException: torch (the ``[train]`` extra) is not installed, naming the extra.
    """
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name in ("torch", "pytorch_msssim"):
            raise click.ClickException(
                f"'surfacenet {command}' needs PyTorch: pip install 'surfacenet[train]'"
            ) from None
        raise


def import_training(module: str, command: str) -> ModuleType:
    """Import ``surfacenet_cli.training.<module>`` for ``surfacenet <command>`` (see
    :func:`import_for_command`)."""
    return import_for_command(f"surfacenet_cli.training.{module}", command)
