"""Every command's help: an example, and no Python types (<list[Path]>, <str>, {path})."""

from __future__ import annotations

import re

import pytest
import typer

from edopipe.cli.app import app, main

COMMANDS = sorted(typer.main.get_command(app).commands)  # type: ignore[attr-defined]


@pytest.mark.parametrize("command", [*COMMANDS, "samples real"])
def test_help_has_an_example_and_plain_type_words(
    command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([*command.split(), "--help"]) == 0
    text = capsys.readouterr().out
    assert "Example: edopipe" in text, command
    assert not re.search(r"<[a-z][\w\[\]|, ]*>|list\[|\{[a-z_]+\}", text), (command, text)
