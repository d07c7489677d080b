"""Shared helpers for the benchmarks: timing and the result table."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Row:
    """One measured comparison: ours against a reference, both in ``unit`` (higher is better
    unless ``lower_is_better``)."""

    name: str
    ours: float
    reference: float
    unit: str
    target: str = ""
    lower_is_better: bool = False
    note: str = ""

    @property
    def ratio(self) -> float:
        """ours / reference."""
        return self.ours / self.reference if self.reference else float("nan")


def best_of(fn: Callable[[], object], repeat: int = 5, number: int = 1) -> float:
    """Best wall time in seconds of ``number`` calls of ``fn``, over ``repeat`` rounds."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def interleaved(
    ours: Callable[[], object], reference: Callable[[], object], repeat: int = 5
) -> tuple[float, float]:
    """Best times of two functions run alternately, so machine noise hits both alike."""
    a, b = interleaved_all([ours, reference], repeat)
    return a, b


def interleaved_all(
    fns: list[Callable[[], object]],
    repeat: int = 5,
    setup: list[Callable[[], object] | None] | None = None,
) -> list[float]:
    """Best times of several functions run in turn, ``repeat`` rounds.

    ``setup[i]``, when given, runs untimed before each call of ``fns[i]`` (clearing the
    previous call's output, say).
    """
    best = [float("inf")] * len(fns)
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            prepare = setup[i] if setup else None
            if prepare is not None:
                prepare()
            t0 = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - t0)
    return best


REPO = Path(__file__).resolve().parent.parent


@contextmanager
def tree_at(commit: str, root: Path, name: str = "base") -> Iterator[Path]:
    """A source tree of ``commit``: ``EDOPIPE_BENCH_BASE`` when set (for the default ``name``),
    else a ``git worktree`` made under ``root / name`` and removed afterwards."""
    given = os.environ.get("EDOPIPE_BENCH_BASE")
    if given and name == "base":
        yield Path(given)
        return
    base = root / name
    git = ["git", "-C", str(REPO), "worktree"]
    subprocess.run([*git, "add", "--detach", str(base), commit], check=True, capture_output=True)
    try:
        yield base
    finally:
        subprocess.run([*git, "remove", "--force", str(base)], check=False, capture_output=True)


def run_in_trees(script: str, trees: dict[str, Path], root: Path, *args: str) -> dict[str, dict]:
    """Run ``benchmarks/<script> TREE *ARGS WORK OUT.json`` for every tree at once, one process
    each (so that load hits all alike); the JSON each writes, by tree name."""
    procs = {}
    for name, tree in trees.items():
        work = root / name
        work.mkdir(parents=True)
        cmd = [sys.executable, str(REPO / "benchmarks" / script), str(tree), *args]
        procs[name] = subprocess.Popen([*cmd, str(work), str(work / "result.json")], cwd=work)
    failed = [name for name, proc in procs.items() if proc.wait() != 0]
    if failed:
        raise RuntimeError(f"{script} failed in the {', '.join(failed)} tree")
    return {name: json.loads((root / name / "result.json").read_text()) for name in trees}


BENCH_README = REPO / "benchmarks" / "README.md"


def write_block(path: Path, name: str, body: str) -> None:
    """Replace the text of ``path`` between ``<!-- NAME -->`` and ``<!-- /NAME -->`` by
    ``body``: where a script writes its own table into a document."""
    begin, end = f"<!-- {name} -->", f"<!-- /{name} -->"
    text = path.read_text(encoding="utf-8")
    if begin not in text or end not in text:
        raise ValueError(f"{path} has no {begin} ... {end} block to write {name} into.")
    start, stop = text.index(begin) + len(begin), text.index(end)
    path.write_text(text[:start] + "\n" + body.strip() + "\n" + text[stop:], encoding="utf-8")
