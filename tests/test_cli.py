"""The command line: help, version, exit codes, info and validate."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from edopipe import __version__
from edopipe.cli import app, main


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--version"]) == 0
    assert __version__ in capsys.readouterr().out


def test_every_command_has_help_with_an_example(capsys: pytest.CaptureFixture[str]) -> None:
    import typer

    names = [c.name for c in typer.main.get_command(app).commands.values()]  # type: ignore[attr-defined]
    assert {"info", "validate", "ingest"} <= set(names)
    for name in names:
        assert main([name, "--help"]) == 0
        assert "Example: edopipe" in capsys.readouterr().out, name


def test_usage_error_exits_2() -> None:
    assert main(["info"]) == 2
    assert main(["no-such-command"]) == 2


def test_info_and_validate(episode: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["info", str(episode)]) == 0
    text = capsys.readouterr().out
    assert "/wrench/a" in text and "edopipe.Wrench" in text and "s001" in text
    assert main(["validate", str(episode.parent)]) == 0
    assert "1 file(s) valid" in capsys.readouterr().out


def test_validate_reports_one_line_per_problem(
    episode: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(episode.read_bytes()[:-3000])
    assert main(["validate", str(bad)]) == 1
    text = capsys.readouterr().out
    assert "bad.mcap:" in text and "Traceback" not in text


def test_console_script_is_installed() -> None:
    exe = Path(sys.executable).with_name("edopipe")
    proc = subprocess.run([str(exe), "--version"], capture_output=True, text=True)
    assert proc.returncode == 0 and __version__ in proc.stdout
