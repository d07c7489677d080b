"""The command line: help, version, exit codes, --json, -v/-q, python -m and completion."""

from __future__ import annotations

import json
import logging
import os
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from edopipe import __version__
from edopipe.cli.app import app, main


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
    assert "rate [Hz]" in text and "first [ns]" in text and "last [ns]" in text  # units kept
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
    import edopipe.cli.app

    calls: list[int] = []
    monkeypatch.setattr(edopipe.cli.app, "tune_allocator", lambda: calls.append(1) or True)
    assert main(["--version"]) == 0
    assert calls == [1]


def json_out(capsys: pytest.CaptureFixture[str]) -> Any:
    """The one JSON document a --json command wrote to stdout (nothing else may be there)."""
    return json.loads(capsys.readouterr().out)


def test_info_json_counts_every_message(episode: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from mcap.reader import make_reader

    assert main(["info", str(episode), "--json"]) == 0
    doc = json_out(capsys)
    assert set(doc) == {
        "path", "size_bytes", "library", "chunks", "compression", "indexed", "start_ns",
        "end_ns", "channels", "metadata",
    }  # fmt: skip
    assert doc["path"] == str(episode) and doc["size_bytes"] == episode.stat().st_size
    with episode.open("rb") as f:
        counts = Counter(ch.topic for _, ch, _ in make_reader(f).iter_messages())
    assert {c["topic"]: c["messages"] for c in doc["channels"]} == counts
    for c in doc["channels"]:
        assert set(c) == {
            "topic", "schema", "encoding", "messages", "first_ns", "last_ns", "rate_hz"
        }  # fmt: skip
        assert doc["start_ns"] <= c["first_ns"] <= c["last_ns"] <= doc["end_ns"]
    meta = {m["name"]: m["data"] for m in doc["metadata"]}
    assert meta["edopipe.episode"]["sample_id"] == "s001"


def test_validate_json_names_the_bad_file(
    episode: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["validate", str(episode), "--json"]) == 0
    assert json_out(capsys) == {
        "files": [{"path": str(episode), "valid": True}], "valid": True, "problems": []
    }  # fmt: skip
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(episode.read_bytes()[:-3000])
    assert main(["validate", str(episode), str(bad), "--json"]) == 1
    captured = capsys.readouterr()
    doc = json.loads(captured.out)
    assert doc["valid"] is False
    assert doc["files"] == [
        {"path": str(episode), "valid": True}, {"path": str(bad), "valid": False}
    ]  # fmt: skip
    assert doc["problems"] and {p["path"] for p in doc["problems"]} == {str(bad)}
    assert "1 of 2 file(s) failed validation" in captured.err


def test_verify_lineage_and_diff_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from tests.datasets.fixtures import write_samples

    eps = tmp_path / "eps"
    write_samples(eps, 10)
    s0, s1, ds = tmp_path / "s0.json", tmp_path / "s1.json", tmp_path / "ds"
    assert main(["split", str(eps), "--out", str(s0), "--ratios", "60/20/20"]) == 0
    assert main(["split", str(eps), "--out", str(s1), "--ratios", "60/20/20", "--seed", "1"]) == 0
    assert main(["export", str(eps), "--split", str(s0), "--out", str(ds)]) == 0
    capsys.readouterr()

    assert main(["verify", str(ds), "--json"]) == 0
    assert json_out(capsys) == {"path": str(ds), "ok": True, "problems": []}

    assert main(["lineage", str(ds), "--json"]) == 0
    doc = json_out(capsys)
    assert doc["path"] and [s["stage"] for s in doc["steps"]][-2:] == ["split", "export"]
    for step in doc["steps"]:
        assert set(step) == {"stage", "version_id", "origin", "params", "inputs", "note"}
    assert doc["steps"][-1]["origin"] == "dataset card"

    assert main(["diff", str(ds), str(ds), "--json"]) == 0
    doc = json_out(capsys)
    assert doc["identical"] is True and doc["samples"]["moved"] == []

    assert main(["diff", str(s0), str(s1)]) == 1  # differ: exit 1, as git diff --exit-code
    assert "~ sample" in capsys.readouterr().out
    assert main(["diff", str(s0), str(s1), "--json"]) == 1
    doc = json_out(capsys)
    assert doc["identical"] is False and doc["samples"]["moved"]
    assert set(doc) == {
        "a", "b", "identical", "episodes", "params", "samples", "statistics_changed"
    }  # fmt: skip
    for m in doc["samples"]["moved"]:
        assert set(m) == {"sample", "from", "to"} and m["from"] != m["to"]

    shard = next(ds.glob("train/interactions-*.arrow"))
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 1
    shard.write_bytes(bytes(data))
    assert main(["verify", str(ds), "--json"]) == 1
    captured = capsys.readouterr()
    doc = json.loads(captured.out)
    assert doc["ok"] is False and any(shard.name in p for p in doc["problems"])
    assert "does not verify" in captured.err


def test_a_failing_json_command_leaves_stdout_empty(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["verify", str(tmp_path / "nope"), "--json"]) == 1
    captured = capsys.readouterr()
    assert captured.out == "" and "does not exist" in captured.err


def test_verbose_and_quiet_set_the_log_level(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from rich.console import Console

    import edopipe.cli.app as cli_mod
    from edopipe.cli.output import configure_logging

    seen: list[tuple[int, int]] = []
    real = cli_mod.configure_logging

    def recording(console: Console, verbose: int, quiet: int) -> None:
        seen.append((verbose, quiet))
        real(console, verbose, quiet)

    monkeypatch.setattr(cli_mod, "configure_logging", recording)
    logger = logging.getLogger("edopipe")
    before = (list(logger.handlers), logger.level, logger.propagate)
    for flags in ([], ["-v"], ["-q"], ["-qq"], ["-v", "-q"]):
        assert main([*flags, "simulate", "--grid", "quick", "--dry-run"]) == 0
        # main puts the logger back as it found it: a script's own logging is kept
        assert (list(logger.handlers), logger.level, logger.propagate) == before
    assert seen == [(0, 0), (1, 0), (0, 1), (0, 2), (1, 1)]

    log = logging.getLogger("edopipe.some.module")
    try:
        for (v, q), level in (((0, 0), logging.INFO), ((1, 0), logging.DEBUG),
                              ((0, 1), logging.WARNING), ((0, 2), logging.ERROR),
                              ((1, 1), logging.INFO)):  # fmt: skip
            configure_logging(Console(stderr=True), v, q)
            assert logger.getEffectiveLevel() == level, (v, q)
        configure_logging(Console(stderr=True), 0, 2)
        capsys.readouterr()
        log.error("the [red]file[/] a[b].mcap is gone")
        log.warning("seen once")
        log.info("not shown under -qq")
        err = capsys.readouterr().err
        assert err == "error: the [red]file[/] a[b].mcap is gone\n"  # as written, no markup
        configure_logging(Console(stderr=True), 0, 0)
        log.info("stage simulate: 12 samples")
        log.warning("seen")
        assert capsys.readouterr().err == "stage simulate: 12 samples\nwarning: seen\n"
    finally:
        logger.handlers[:] = before[0]
        logger.setLevel(before[1])
        logger.propagate = before[2]


def test_python_dash_m_and_shell_completion(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "edopipe", "--version"], capture_output=True, text=True,
        cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0 and proc.stdout.strip() == f"edopipe {__version__}"
    env = {**os.environ, "_EDOPIPE_COMPLETE": "complete_bash", "COMP_WORDS": "edopipe si",
           "COMP_CWORD": "1"}  # fmt: skip
    exe = Path(sys.executable).with_name("edopipe")
    proc = subprocess.run([str(exe)], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert proc.returncode == 0 and proc.stdout.split() == ["simulate"]


# `edopipe demo` itself, the real pipeline end to end: tests/test_readme.py.


def test_demo_resolves_the_built_in_pipelines_by_name(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import edopipe.pipeline.runner
    from edopipe.errors import EdopipeError

    calls: list[tuple[Path, Path | None]] = []

    def stop_at_once(pipeline: Path, *, store: Path | None = None, **_: Any) -> None:
        calls.append((pipeline, store))
        raise EdopipeError("stopped before the first stage")

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(edopipe.pipeline.runner, "run", stop_at_once)
    assert main(["demo"]) == 1
    assert main(["demo", "--pipeline", "sim-paper", "--store", "elsewhere"]) == 1
    assert calls == [("sim-quick", Path("data/store")), ("sim-paper", Path("elsewhere"))]


def test_run_status_dag_and_gc_take_built_in_names_and_pipelines_lists_and_copies_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from edopipe.runtime.builtin import pipeline_names, pipelines_dir

    monkeypatch.chdir(tmp_path)
    assert main(["pipelines"]) == 0
    listed = capsys.readouterr().out
    for name in pipeline_names():
        assert re.search(rf"^{name}: .+\n  stages: ", listed, re.M), name
    assert main(["dag", "real-bandage"]) == 0
    assert "ingest (ingest) <- nothing upstream" in capsys.readouterr().out
    assert main(["status", "sim-quick"]) == 0
    assert "store data/store: no run of it recorded" in capsys.readouterr().out
    assert main(["run", "sim-quick", "--dry-run"]) == 0
    assert "simulate" in capsys.readouterr().out
    assert main(["gc", "sim-quick", "--dry-run"]) == 1  # its store, ./data/store, is not made yet
    assert "The store data/store does not exist" in capsys.readouterr().err
    assert not (tmp_path / "data").exists()  # nothing written by any of them
    assert main(["run", "sim-quik"]) == 2
    err = capsys.readouterr().err
    assert "'sim-quik' is neither a pipeline file nor a built-in pipeline" in err
    assert "Did you mean 'sim-quick'?" in err
    assert main(["pipelines", "--copy", "mine"]) == 0
    copied = sorted(
        p.relative_to(tmp_path / "mine").as_posix() for p in (tmp_path / "mine").rglob("*.toml")
    )
    assert copied == sorted(
        [f"{n}.toml" for n in pipeline_names()]
        + [f"grids/{g.name}" for g in (pipelines_dir() / "grids").glob("*.toml")]
    )
    assert main(["pipelines", "--copy", "mine"]) == 1
    assert "already exists" in capsys.readouterr().err
    assert main(["dag", "mine/sim-paper-subset.toml"]) == 0
    assert main(["demo", "--pipeline", "sim-quik"]) == 2
    assert "Did you mean 'sim-quick'?" in capsys.readouterr().err


def test_split_holdout_option_is_checked_before_anything_is_read(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for bad in ("elastic_stiffness=1", "=1:2", "elastic_stiffness=a:2"):
        args = ["split", str(tmp_path / "none"), "--out", str(tmp_path / "s.json")]
        assert main([*args, "--holdout", bad]) == 2
        assert f"--holdout expects NAME=LOW:HIGH, got {bad!r}." in capsys.readouterr().err
    assert not (tmp_path / "s.json").exists()


def test_push_and_pull_refuse_a_missing_source_store(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["push", str(tmp_path / "nope"), str(tmp_path / "remote")]) == 1
    err = " ".join(capsys.readouterr().err.split())  # unwrapped
    assert "does not exist; give the folder `edopipe run` uses (the source of the push)" in err
    assert main(["pull", str(tmp_path / "nope"), str(tmp_path / "store"), "--json"]) == 1
    captured = capsys.readouterr()
    assert captured.out == "" and "(the source of the pull)" in " ".join(captured.err.split())
    assert not (tmp_path / "remote").exists() and not (tmp_path / "store").exists()


def test_extract_and_smooth_through_the_rig_sensors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from edopipe.sim.grid import SimConfig, grid_from_values
    from edopipe.sim.run import simulate

    tiny = SimConfig(rows=5, cols=5, settle_steps=24, pull_steps=30, pull_observations=31)
    grid = grid_from_values("tiny", (20.0,), (1.0,), tiny)
    simulate("pull", grid, tmp_path / "sim", workers=1, executor="serial", progress=False)
    graphs, forces = str(tmp_path / "g"), str(tmp_path / "f")
    argv = ["extract-graphs", str(tmp_path / "sim"), "--out", graphs, "--executor", "serial"]
    assert main([*argv, "--graph-source", "camera", "--sensor-model", "rig"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "extract-graphs: 1 written" in text
    assert "camera graphs against the mesh, over the 1 episode(s) written: mean" in text
    argv = ["smooth-forces", graphs, "--out", forces, "--executor", "serial"]
    assert main([*argv, "--sensor-model", "rig", "--sensor-seed", "3"]) == 0
    assert "smooth-forces: 1 written" in capsys.readouterr().out
