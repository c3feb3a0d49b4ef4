"""The ``surfacenet`` click group.

Each subcommand lives in its own module under :mod:`surfacenet_cli.commands` and is imported only
when it runs, so ``surfacenet --version`` and ``surfacenet capture`` never import torch.
Commands parse options, call library functions, drive progress bars and set exit codes; library
code raises :class:`~surfacenet_cli.errors.SurfaceNetError` and never prints.
"""

from __future__ import annotations

import click

from . import __version__
from .commands import import_for_command

#: command name -> "module:attribute" of its click command.
COMMANDS: dict[str, tuple[str, str]] = {
    "capture": ("surfacenet_cli.commands.capture:capture", "Photo(s) in, SVBRDF maps out (ONNX, no torch)."),
    "capture-set": ("surfacenet_cli.commands.capture_set:capture_set",
                    "Several flash photos of one surface in, fitted maps out (needs [fit])."),
    "marker-sheet": ("surfacenet_cli.commands.marker_sheet:marker_sheet",
                     "Write the printable marker sheet for capture-set."),
    "render": ("surfacenet_cli.commands.render:render", "Relight a material; write a contact sheet."),
    "eval": ("surfacenet_cli.commands.evaluate:evaluate", "Paper metrics of a model or of predicted maps."),
    "synth": ("surfacenet_cli.commands.synth:synth", "Write random procedural materials."),
    "train": ("surfacenet_cli.commands.train:train", "Train a generator (needs the [train] extra)."),
    "export": ("surfacenet_cli.commands.export:export", "Export a checkpoint to ONNX (needs [train])."),
    "fidelity": ("surfacenet_cli.commands.fidelity:fidelity", "Check the renderer against des19 renders."),
    "view": ("surfacenet_cli.commands.view:view", "Write a material's preview page (offline HTML)."),
}


class LazyGroup(click.Group):
    """A group whose subcommands are imported on first use."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in COMMANDS:
            return None
        target, _ = COMMANDS[cmd_name]
        module_name, attr = target.split(":")
        module = import_for_command(module_name, cmd_name)
        return getattr(module, attr)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        # List commands from the table, without importing them.
        rows = [(name, COMMANDS[name][1]) for name in self.list_commands(ctx)]
        with formatter.section("Commands"):
            formatter.write_dl(rows)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="surfacenet")
def main() -> None:
    """SurfaceNet: SVBRDF (diffuse, normal, roughness, specular) from a single photo."""
