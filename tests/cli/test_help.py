"""Every command's help: an example, and no Python types (<list[Path]>, <str>, {path})."""

from __future__ import annotations

import re
from pathlib import Path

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


@pytest.mark.parametrize("command", [*COMMANDS, "samples real"])
def test_a_usage_mistake_exits_2_in_the_one_error_style(
    command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([*command.split(), "--no-such-flag"]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert err.startswith("error: No such option: --no-such-flag"), err
    assert f"See `edopipe {command} --help`." in err and "Usage:" not in err


def test_mistakes_in_a_manifest_and_a_pipeline_file_exit_2_in_the_same_style(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "rec").mkdir()
    (tmp_path / "m.toml").write_text('[[recordings]]\nrecording = "rec"\nsample_id = "s"\n')
    rc = main(["ingest", str(tmp_path / "rec"), "--manifest", str(tmp_path / "m.toml"), "--out",
               str(tmp_path / "out")])  # fmt: skip
    err = " ".join(capsys.readouterr().err.split())
    assert rc == 2 and err.startswith("error: ") and "unknown key(s) 'recordings'" in err
    (tmp_path / "p.toml").write_text('[[stages]]\nstage = "simulat"\n')
    assert main(["run", str(tmp_path / "p.toml")]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert err.startswith("error: ") and "Did you mean 'simulate'?" in err
