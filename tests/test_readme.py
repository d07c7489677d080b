"""The README as a new user reads it: its quickstart runs as written from an empty folder,
every flag it shows exists, and its demo table is what the demo prints."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import typer

from benchmarks.noise_floor import noise_floor
from benchmarks.readme_tables import readme_rows, table_rows
from edopipe.cli.app import app

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
GROUP = typer.main.get_command(app)


def _block_after(heading: str) -> str:
    """The first fenced block (without a language) after ``heading``."""
    rest = README[README.index(heading) :]
    return re.search(r"\n```\n(.*?)\n```", rest, re.S).group(1)  # type: ignore[union-attr]


def _command(words: list[str]) -> tuple[str, object] | None:
    """The (name, click command) the words after `edopipe` call, or None."""
    cmds = GROUP.commands  # type: ignore[attr-defined]
    if not words or words[0] not in cmds:
        return None
    cmd = cmds[words[0]]
    if words[0] == "samples" and len(words) > 1:
        return f"samples {words[1]}", cmd.commands[words[1]]  # type: ignore[attr-defined]
    return words[0], cmd


def test_every_flag_the_readme_shows_exists() -> None:
    checked = 0
    for line in re.findall(r"edopipe ([a-z][^`\n|]*)", README):
        words = line.replace("\\", " ").split()
        found = _command(words)
        if found is None:
            continue
        name, cmd = found
        known = {o for p in cmd.params for o in (*p.opts, *p.secondary_opts)}  # type: ignore[attr-defined]
        known |= {"--help"}
        for flag in re.findall(r"(?<![\w-])(--?[A-Za-z][\w-]*)", " ".join(words)):
            assert flag in known, f"README: `edopipe {name}` has no {flag} ({line.strip()})"
            checked += 1
    assert checked > 30


@pytest.mark.slow
def test_the_quickstart_runs_as_written_from_an_empty_folder(tmp_path: Path) -> None:
    script = _block_after("## Quickstart")
    assert script.startswith("mkdir ") and "edopipe run real-bandage" in script
    shim = tmp_path / "bin" / "edopipe"
    shim.parent.mkdir()
    shim.write_text(f'#!/bin/sh\nexec {sys.executable} -m edopipe "$@"\n')
    shim.chmod(0o755)
    env = {**os.environ, "PATH": f"{shim.parent}{os.pathsep}{os.environ['PATH']}"}
    done = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", script],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    work = tmp_path / "try-edopipe"
    assert (work / "data" / "episodes" / "t01.bandage.mcap").is_file()
    ref = work / "data" / "store" / "refs" / "real-bandage.json"
    assert ref.is_file(), done.stderr[-2000:]
    assert "/wrench/a" in done.stdout  # the manifest named the sensors


def _demo(cwd: Path) -> str:
    """``edopipe demo`` into ``cwd/store`` as a fresh process runs it; its stdout."""
    done = subprocess.run(
        [sys.executable, "-m", "edopipe", "demo", "--store", "store"],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


@pytest.mark.slow
def test_the_demo_runs_as_the_readme_says_and_reruns_from_its_cache(tmp_path: Path) -> None:
    """`edopipe demo` end to end, as it ships: the built-in sim-quick pipeline into a store,
    its first episode shown, its table (the README's, row for row) and its figures printed; a
    second demo skips every stage."""
    first = _demo(tmp_path)
    stages = ["simulate", "extract-graphs", "smooth-forces", "split", "export", "train"]
    for stage in [*stages, "evaluate"]:
        assert re.search(rf"^{stage} [0-9a-f]{{16}} ran in ", first, re.M), stage
    # `edopipe info` of the first simulated episode, then the table and the figures
    assert re.search(r"store/simulate/[0-9a-f]{16}/k10\.0-b0\.01\.bandage\.mcap", first)
    assert "metadata: edopipe.episode" in first
    rows = re.findall(r"^\| ([^|]+?) +\| +\d+\.\d+ ± \d+\.\d+ \| +\d+\.\d+ ± ", first, re.M)
    assert rows[:5] == ["NC", "EDO1", "EDO-Net", "OS", "OF"], rows
    assert "floor: sensor: the mesh's true δG" in rows
    figures = re.findall(r"^figure: (\S+\.png)$", first, re.M)
    assert len(figures) == 5 and all((tmp_path / f).is_file() for f in figures), figures
    printed = table_rows(first)
    assert printed, first[-2000:]
    assert readme_rows(README) == printed, (
        "README.md's demo table is stale: run `make demo`, then "
        "`python -m benchmarks.readme_tables`"
    )
    # the noise floor rebuilds the demo's own measurement exactly, then draws a second one
    same = noise_floor(tmp_path / "store", "sim-quick", offset=0)
    assert same is not None and same.cloths == 2 and same.mean == {"lift": 0.0, "bandage": 0.0}
    floor = noise_floor(tmp_path / "store", "sim-quick")
    assert floor is not None and all(0 < m < 1 for m in floor.mean.values()), floor
    again = _demo(tmp_path)
    for stage in [*stages, "evaluate"]:
        assert re.search(rf"^{stage} [0-9a-f]{{16}} skipped: ", again, re.M), stage
    assert "ran in" not in again
    assert table_rows(again) == printed
