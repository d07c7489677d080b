"""What the command line prints: progress bars, stage summaries, `info` and run results.

Every print here and in :mod:`edopipe.cli` goes to a Console without markup, or with markup
and every piece of text escaped, so that names holding "[...]" are shown as written.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from edopipe.errors import PartialFailure


def progress_bar(
    console: Console, items: Iterator[Path], total: int, label: str = "working"
) -> Iterator[Path]:
    """Wrap an iterator of paths in a rich progress bar with a count and an ETA."""
    with Progress(
        TextColumn(f"[bold]{escape(label)}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.description}"),
        console=console,
        transient=False,
    ) as bar:
        task = bar.add_task("", total=total)
        for item in items:
            bar.update(task, description=escape(item.name))
            yield item
            bar.advance(task)


def stage_summary(console: Console, out: Console, report: object) -> None:
    """Print the failures and the counts of a stage; raise PartialFailure when some failed."""
    from edopipe.process import StageReport

    assert isinstance(report, StageReport)
    for path, why in report.failed:
        console.print(
            f"[red]failed {escape(str(path))}:[/] {escape(why)}", highlight=False, markup=True
        )
    out.print(
        f"{report.stage}: {len(report.written)} written, {len(report.skipped)} skipped "
        f"(already complete), {len(report.failed)} failed."
    )
    if report.failed:
        raise PartialFailure(f"{len(report.failed)} episode(s) failed in {report.stage}.")


def show_info(out: Console, fi: Any) -> None:
    """Print what :func:`edopipe.inspect.info` found in an MCAP file."""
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
    from edopipe.pipeline import RunReport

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
