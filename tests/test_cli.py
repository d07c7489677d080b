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


def test_split_export_verify_diff_lineage(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tests.datasets.fixtures import write_samples

    eps = tmp_path / "eps"
    write_samples(eps, 10)
    split_file = tmp_path / "split.json"
    assert main(["split", str(eps), "--out", str(split_file), "--ratios", "80/10/10"]) == 0
    assert "train: 8 samples" in capsys.readouterr().out
    assert main(["split", str(eps), "--out", str(split_file)]) == 1  # refuses to overwrite
    assert main(["split", str(eps), "--out", str(tmp_path / "x.json"), "--ratios", "a/b"]) == 2
    ds = tmp_path / "ds"
    assert main(["export", str(eps), "--split", str(split_file), "--out", str(ds)]) == 0
    assert "dataset version" in capsys.readouterr().out
    assert main(["verify", str(ds)]) == 0
    assert main(["lineage", str(ds)]) == 0
    assert "split" in capsys.readouterr().out
    assert main(["diff", str(ds), str(ds)]) == 0
    shard = next(ds.glob("train/interactions-*.arrow"))
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 1
    shard.write_bytes(bytes(data))
    capsys.readouterr()
    assert main(["verify", str(ds)]) == 1
    assert shard.name in capsys.readouterr().out


def test_simulate_dry_run_shows_the_paper_grid(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--grid", "paper", "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "143 samples" in text and "k46.0-b5.01" in text and "k10.0-b0.01" in text
    assert main(["simulate", "--grid", "quick"]) == 2


def test_the_cli_tunes_the_allocator(monkeypatch: pytest.MonkeyPatch) -> None:
    import edopipe.cli

    calls: list[int] = []
    monkeypatch.setattr(edopipe.cli, "tune_allocator", lambda: calls.append(1) or True)
    assert main(["--version"]) == 0
    assert calls == [1]
