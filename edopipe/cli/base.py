"""The consoles every command prints to, and the group each command module registers on."""

from __future__ import annotations

import sys
from typing import Any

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


_WORDS = {"path": "PATH", "int": "INTEGER", "float": "NUMBER", "str": "TEXT"}


def _plain(label: str) -> str:
    """A typer type label (``<list[Path]>``, ``<path>``, ``<int>``, ``<a|b>``) as the word a
    help page shows (``PATH``, ``INTEGER``, ``a|b``)."""
    inner = label.strip("<>")
    if inner.startswith("list[") and inner.endswith("]"):
        inner = inner[5:-1]
    return _WORDS.get(inner.lower(), inner)


def _display_type(param: Any, original: Any) -> Any:
    def display_type(ctx: Any) -> str:
        return _plain(original(ctx))

    return display_type


def _usage_name(param: Any) -> Any:
    def usage_display_name() -> str:
        name = str(param.metavar or param.name or "").upper()
        if not param.required:
            name = f"[{name}]"
        return name + ("..." if param.nargs != 1 else "")

    return usage_display_name


def _column_name(param: Any, original: Any) -> Any:
    def rich_display_name() -> str:
        return str(original()).upper()

    return rich_display_name


def plain_help(command: Any) -> Any:
    """``command`` (a click command or group made by typer) and every command under it, with
    plain type words in their help.

    What typer 0.29 lacks: help without Python types. Its help shows ``<list[Path]>`` and
    ``<str>`` after each option and ``{path}`` for a required argument in the usage line;
    these show ``PATH``, ``TEXT`` and ``PATH`` instead. Each parameter gets the two methods
    that draw them, wrapping typer's own; nothing else changes."""
    for param in getattr(command, "params", ()):
        if getattr(param, "_plain", False):
            continue
        param.display_type = _display_type(param, param.display_type)
        if hasattr(param, "_usage_display_name"):  # an argument: its name as the usage shows it
            param._usage_display_name = _usage_name(param)
            param._rich_display_name = _column_name(param, param._rich_display_name)
        param._plain = True
    for sub in getattr(command, "commands", {}).values():
        plain_help(sub)
    return command
