"""Every command's help: an example, and no Python types (<list[Path]>, <str>, {path})."""

from __future__ import annotations

import re
import shutil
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


def test_a_mistake_in_one_manifest_entry_fails_that_recording_and_exits_2(
    tmp_path: Path, one_textile: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rec = tmp_path / "rec"
    shutil.copytree(one_textile, rec)
    manifest = rec / "manifest.toml"
    text = manifest.read_text()
    assert 'environment = "bandage"' in text
    manifest.write_text(text.replace('environment = "bandage"', 'environment = "bandgae"'))
    out = tmp_path / "out"
    rc = main(["ingest", str(rec / "t01-pull"), str(rec / "t01-bandage"), "--manifest",
               str(manifest), "--out", str(out)])  # fmt: skip
    captured = capsys.readouterr()
    err = " ".join(captured.err.split())
    assert rc == 2, err
    assert "environment 'bandgae'" in err and "Did you mean 'bandage'?" in err, err
    assert "1 of 2 recording(s) failed, 1 of them for a mistake in the manifest" in err, err
    assert [p.name for p in out.iterdir() if p.suffix == ".mcap"] == ["t01.pull.mcap"]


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
