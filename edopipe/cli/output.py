"""What the command line prints: progress bars, stage summaries, `info`, run results, --json.

Every print here and in :mod:`edopipe.cli.app` goes to a Console without markup, or with markup
and every piece of text escaped, so that names holding "[...]" are shown as written.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from enum import Enum
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.progress import (
    Progress,
)
from rich.table import Table

from edopipe.errors import LossyResult, PartialFailure, UsageError
from edopipe.runtime.bars import bar


def progress_bar(
    console: Console, items: Iterator[Path], total: int, label: str = "working"
) -> Iterator[Path]:
    """Wrap an iterator of paths in a rich progress bar with a count and an ETA."""
    with bar(label, console=console) as shown:
        task = shown.add_task("", total=total)
        for item in items:
            shown.update(task, description=escape(item.name))
            yield item
            shown.advance(task)


def stage_summary(console: Console, out: Console, report: object) -> None:
    """Print the failures and the counts of a stage; raise PartialFailure when some failed."""
    from edopipe.preprocess.run import StageReport

    assert isinstance(report, StageReport)
    for path, why in report.failed:
        console.print(
            f"[red]failed {escape(str(path))}:[/] {escape(why)}", highlight=False, markup=True
        )
    out.print(
        f"{report.stage}: {len(report.written)} written, {len(report.skipped)} skipped "
        f"(already complete), {len(report.failed)} failed."
    )
    for line in report.notes():
        out.print(line, markup=False, highlight=False)
    if report.failed:
        raise PartialFailure(f"{len(report.failed)} episode(s) failed in {report.stage}.")


def show_info(out: Console, fi: Any) -> None:
    """Print what :func:`edopipe.io.mcapinfo.info` found in an MCAP file."""
    span = fi.span_ns
    out.print(
        f"[bold]{escape(str(fi.path))}[/]  {fi.size / 1e6:.2f} MB, written by "
        f"{escape(repr(fi.library))}",
        markup=True,
    )
    if span:
        out.print(
            f"time span {span[0]} .. {span[1]} ns ({(span[1] - span[0]) / 1e9:.3f} s), "
            f"{fi.chunks} chunks ({escape(', '.join(fi.compression) or 'none')})"
            + ("" if fi.indexed else ", [red]no index (truncated?)[/]"),
            markup=True,
        )
    table = Table(title="channels")
    for col in ("topic", "schema", "encoding", "messages", "rate [Hz]", "first [ns]", "last [ns]"):
        table.add_column(col, justify="right" if col[0] in "mrfl" else "left")
    for c in fi.channels:
        rate = c.rate_hz
        table.add_row(
            c.topic,
            c.schema,
            c.encoding,
            str(c.count),
            f"{rate:.1f}" if rate else "-",
            str(c.first_ns if c.first_ns is not None else "-"),
            str(c.last_ns if c.last_ns is not None else "-"),
        )
    out.print(table)
    for name, data in fi.metadata:
        mt = Table(title=f"metadata: {name}", show_header=False)
        mt.add_column("key")
        mt.add_column("value", overflow="fold")
        for k, v in data.items():
            mt.add_row(k, v if len(v) < 400 else v[:400] + " ...")
        out.print(mt)


def shown(path: Path) -> str:
    """A path as the user would type it: relative to the working folder when inside it."""
    resolved = path.resolve()
    try:
        return str(resolved.relative_to(Path.cwd()))
    except ValueError:
        return str(resolved)


def show_results(out: Console, report: object) -> None:
    """Print the generalisation table and the figure paths of a run's evaluate stage."""
    from edopipe.pipeline.runner import RunReport

    assert isinstance(report, RunReport)
    for stage in report.stages:
        if stage.stage != "evaluate":
            continue
        table = stage.out_dir / "generalisation.md"
        if table.is_file():
            out.print(table.read_text(encoding="utf-8"), markup=False, highlight=False)
        for png in sorted(stage.out_dir.glob("*.png")):
            out.print(f"figure: {shown(png)}")
        report_md = stage.out_dir / "report.md"
        if report_md.is_file():
            out.print(f"report: {shown(report_md)}")


def show_grid(out: Console, grid: Any) -> None:
    """Print the samples of an :class:`edopipe.sim.grid.Grid` (``simulate --dry-run``)."""
    table = Table(title=f"grid {grid.name}: {len(grid)} samples")
    table.add_column("#", justify="right")
    table.add_column("sample id")
    table.add_column("elastic stiffness", justify="right")
    table.add_column("bending stiffness", justify="right")
    for i, row in enumerate(grid.rows()):
        table.add_row(
            str(i),
            row["sample_id"],
            f"{row['elastic_stiffness']:g}",
            f"{row['bending_stiffness']:g}",
        )
    out.print(table)


def show_sample_set(out: Console, s: Any) -> None:
    """Print what :func:`edopipe.ingest.synthetic.write_real_samples` wrote, and the next
    command."""
    out.print(
        f"wrote {shown(s.root)}: {len(s.recordings)} rosbag2 recordings, a pull and a bandage "
        f"of each of {len(s.textiles)} textile(s), {s.bytes / 1e6:.1f} MB",
        highlight=False,
    )
    for t in s.textiles:
        props = (
            f"elastic_stiffness {t.elastic_stiffness:g}, bending {t.bending:g}"
            if t.labelled
            else "no physical properties in the manifest"
        )
        out.print(f"  {t.sample_id}  {t.material:<14} {props}", highlight=False)
    root = shown(s.root)
    out.print(f"manifest: {shown(s.manifest)}", highlight=False)
    out.print(
        f"next: edopipe ingest {root}/* --manifest {root}/manifest.toml --out data/episodes\n"
        "  (or write the set to data/recordings/real-bandage and run "
        "edopipe run real-bandage)",
        highlight=False,
        markup=False,
        soft_wrap=True,  # one line, to copy
    )


# --------------------------------------------------------------------------------------------
# --json: one JSON document on stdout, with the keys documented in docs/cli-json.md


def print_json(data: Mapping[str, Any]) -> None:
    """Write ``data`` to stdout as one JSON document (sorted keys, UTF-8, a final newline).

    Written to ``sys.stdout`` directly, not through rich: no colour, wrapping or markup may
    reach a script's parser. Values JSON lacks (paths, enums, tuples) are converted first.
    """
    sys.stdout.write(json.dumps(_plain(data), indent=2, sort_keys=True, ensure_ascii=False))
    sys.stdout.write("\n")
    sys.stdout.flush()


def _plain(value: Any) -> Any:
    """``value`` with paths as strings, enums as their values and tuples as lists."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, Enum):
        return _plain(value.value)
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no NaN or infinity
    return value


def info_json(fi: Any) -> dict[str, Any]:
    """``edopipe info --json``: an :class:`edopipe.io.mcapinfo.FileInfo` as a JSON object."""
    span = fi.span_ns
    return {
        "path": fi.path,
        "size_bytes": fi.size,
        "library": fi.library,
        "chunks": fi.chunks,
        "compression": list(fi.compression),
        "indexed": fi.indexed,
        "start_ns": span[0] if span else None,
        "end_ns": span[1] if span else None,
        "channels": [
            {
                "topic": c.topic,
                "schema": c.schema,
                "encoding": c.encoding,
                "messages": c.count,
                "first_ns": c.first_ns,
                "last_ns": c.last_ns,
                "rate_hz": c.rate_hz,
            }
            for c in fi.channels
        ],
        "metadata": [{"name": name, "data": dict(data)} for name, data in fi.metadata],
    }


def validate_json(files: Sequence[Path], problems: Sequence[Any]) -> dict[str, Any]:
    """``edopipe validate --json``: the files checked and one object per problem found."""
    bad = {p.path for p in problems}
    return {
        "files": [{"path": f, "valid": f not in bad} for f in files],
        "valid": not problems,
        "problems": [{"path": p.path, "message": p.message} for p in problems],
    }


def lineage_json(chain: Any) -> dict[str, Any]:
    """``edopipe lineage --json``: a :class:`edopipe.datasets.Lineage`, upstream first."""
    return {
        "path": chain.path,
        "steps": [
            {
                "stage": s.stage,
                "version_id": s.version_id,
                "origin": s.origin,
                "params": dict(s.params),
                "inputs": list(s.inputs),
                "note": s.note,
            }
            for s in chain.steps
        ],
    }


def diff_json(d: Any) -> dict[str, Any]:
    """``edopipe diff --json``: a :class:`edopipe.datasets.DatasetDiff`."""
    return {
        "a": d.a,
        "b": d.b,
        "identical": d.identical,
        "episodes": {
            "added": list(d.episodes_added),
            "removed": list(d.episodes_removed),
            "changed": list(d.episodes_changed),
        },
        "params": [{"key": p.key, "a": p.a, "b": p.b} for p in d.params],
        "samples": {
            "moved": [{"sample": s, "from": x, "to": y} for s, x, y in d.moved],
            "added": [{"sample": s, "split": x} for s, x in d.samples_added],
            "removed": [{"sample": s, "split": x} for s, x in d.samples_removed],
        },
        "statistics_changed": list(d.statistics_changed),
    }


def verify_json(path: Path | str, problems: Sequence[str]) -> dict[str, Any]:
    """``edopipe verify --json``: whether every file matches its recorded hash, and what not."""
    return {"path": path, "ok": not problems, "problems": list(problems)}


# --------------------------------------------------------------------------------------------
# Logging: library messages on stderr, at the level -v / -q choose


class ConsoleLogHandler(logging.Handler):
    """Print log records on the stderr console, as plain text (never read as markup).

    Through the console, not a bare stream, so that a message logged while a progress bar is
    drawn appears above the bar instead of tearing it. Info is printed as written; warnings
    and errors start with their level ("warning: ...").
    """

    def __init__(self, console: Console) -> None:
        super().__init__()
        self.console = console

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = self.format(record)
            if record.levelno >= logging.WARNING:
                text = f"{record.levelname.lower()}: {text}"
            self.console.print(text, markup=False, highlight=False, soft_wrap=True)
        except Exception:  # a broken stderr must not end the command
            self.handleError(record)


def configure_logging(console: Console, verbose: int, quiet: int) -> None:
    """Send the ``edopipe`` loggers to ``console`` at the level of ``-v`` / ``-q``.

    The default shows info (what each stage does); ``-q`` only warnings, ``-qq`` only errors;
    ``-v`` adds debug messages. Calling it again (as tests do) replaces the earlier handler.
    """
    n = verbose - quiet
    level = logging.DEBUG if n > 0 else logging.INFO if n == 0 else logging.WARNING
    if n < -1:
        level = logging.ERROR
    logger = logging.getLogger("edopipe")
    for h in [h for h in logger.handlers if isinstance(h, ConsoleLogHandler)]:
        logger.removeHandler(h)
    handler = ConsoleLogHandler(console)
    handler.setFormatter(logging.Formatter("%(message)s"))
    logger.addHandler(handler)
    logger.setLevel(level)
    logger.propagate = False


# --------------------------------------------------------------------------------------------
# Reports of single commands


def show_lines(out: Console, lines: Sequence[str]) -> None:
    """Print lines as written (no markup, no highlighting)."""
    for line in lines:
        out.print(line, markup=False, highlight=False)


def show_ingest(console: Console, out: Console, report: Any, sources: int) -> None:
    """Print what :func:`edopipe.ingest.ingest` wrote, warned, salvaged and failed; raise
    PartialFailure when a recording failed, LossyResult when one was salvaged with losses."""
    for p in report.written:
        out.print(f"wrote {p}")
    for src, why in report.warnings:
        console.print(
            f"[yellow]warning {escape(str(src))}:[/] {escape(why)}", highlight=False, markup=True
        )
    for src, why in report.lossy:
        console.print(f"[yellow]salvaged {escape(str(src))}: {escape(why)}[/]", markup=True)
    for src, why in report.failed:
        console.print(
            f"[red]failed {escape(str(src))}:[/] {escape(why)}", highlight=False, markup=True
        )
    out.print(
        f"{len(report.written)} episode(s) written, {len(report.failed)} failed, "
        f"{len(report.lossy)} salvaged with losses."
    )
    if report.mistakes:  # the others are written; the user fixes the manifest or options
        raise UsageError(
            f"{len(report.failed)} of {sources} recording(s) failed, {len(report.mistakes)} of "
            "them for a mistake in the manifest or the options (above); fix it and ingest "
            "those again."
        )
    if report.failed:
        raise PartialFailure(f"{len(report.failed)} of {sources} recording(s) failed.")
    if report.lossy:
        raise LossyResult(f"{len(report.lossy)} recording(s) were salvaged with losses.")


def show_split(out: Console, result: Any) -> None:
    """Print the samples per split of :func:`edopipe.datasets.split` and the file written."""
    for name, ids in result.splits.items():
        out.print(f"{name}: {len(ids)} samples")
    out.print(f"wrote {result.path} (split {result.id})")


def show_export(out: Console, result: Any) -> None:
    """Print the samples and datapoints per split of :func:`edopipe.datasets.export`."""
    for name, n in result.samples.items():
        points = ", ".join(f"{e} {k}" for e, k in result.datapoints.get(name, {}).items())
        out.print(f"{name}: {n} samples ({points})")
    out.print(f"wrote {result.out_dir} (dataset version {result.version_id})")


BAR_MIN_VERSIONS = 4  # a transfer of fewer versions shows no bar (unless it is large)
BAR_MIN_BYTES = 50_000_000


@contextlib.contextmanager
def transfer_bar(console: Console) -> Iterator[Callable[[Any], None]]:
    """A progress callback for :func:`edopipe.store.remote.transfer`: a bar over bytes on
    ``console``, drawn once the transfer is more than a few versions or large."""
    copying: Progress | None = None  # drawn from the first update worth a bar
    task = None
    try:

        def update(p: Any) -> None:
            nonlocal copying, task
            if copying is None:
                if p.total_versions < BAR_MIN_VERSIONS and p.total_bytes < BAR_MIN_BYTES:
                    return
                copying = bar("copy", size=True, console=console)
                copying.start()
                task = copying.add_task("", total=p.total_bytes)
            assert task is not None
            copying.update(
                task,
                completed=p.done_bytes,
                description=escape(f"{p.done_versions + 1}/{p.total_versions} {p.current}"),
            )

        yield update
    finally:
        if copying is not None:
            copying.stop()


def show_transfer(out: Console, report: Any, as_json: bool) -> None:
    """Print a :class:`edopipe.store.remote.TransferReport` (lines, or ``--json``); raise
    LossyResult when a version or ref did not arrive."""
    if as_json:
        print_json(report.to_json())
    else:
        for line in report.lines():  # one line each, however long its paths: to grep
            out.print(line, markup=False, highlight=False, soft_wrap=True)
    report.raise_for_failures()
