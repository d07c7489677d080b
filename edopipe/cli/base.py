"""The consoles every command prints to, and the group each command module registers on."""

from __future__ import annotations

import sys

import typer
from rich.console import Console

# Wide output when piped, so tables are not cut to 80 columns in logs. No markup unless a
# print asks for it (markup=True, with every piece of text in it escaped): a path, topic or
# message holding "[red]" or "[/]" is shown as written, never styled or a MarkupError.
console = Console(stderr=True, width=None if sys.stderr.isatty() else 160, markup=False)
out = Console(width=None if sys.stdout.isatty() else 160, markup=False)


def command_group() -> typer.Typer:
    """A group of commands for :mod:`edopipe.cli.app` to add to the application, whose help
    is plain text like the application's: "[m]" and "[[stages]]" must show as written."""
    return typer.Typer(pretty_exceptions_enable=False, rich_markup_mode=None)
