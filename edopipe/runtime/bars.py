"""The one look of edopipe's progress bars, for every job that takes more than a few seconds.

rich draws them; what this adds is the columns every command shares (a bold title, the bar,
done/total, elapsed time and the time left), with every piece of text escaped, on the console
the ``edopipe`` log records are printed on, so that a line logged while a bar is live is
printed above it instead of tearing it."""

from __future__ import annotations

from typing import TYPE_CHECKING

from edopipe.runtime.allocator import log_console

if TYPE_CHECKING:
    from rich.console import Console
    from rich.progress import Progress


def bar(
    title: str,
    *columns: str,
    eta: bool = True,
    size: bool = False,
    enabled: bool = True,
    console: Console | None = None,
) -> Progress:
    """A rich :class:`~rich.progress.Progress`: ``title`` (escaped) and each task's
    description, the bar, done/total (with ``size``: the bytes done and the rate), the text
    ``columns`` (rich templates such as ``"{task.fields[loss]}"``, written by the caller), the
    elapsed time and, with ``eta``, the time left. On ``console`` (default: the log console);
    a disabled one draws nothing."""
    from rich.markup import escape
    from rich.progress import (
        BarColumn,
        DownloadColumn,
        MofNCompleteColumn,
        Progress,
        ProgressColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
        TransferSpeedColumn,
    )

    head = f"[bold]{escape(title)}[/bold] {{task.description}}" if title else "{task.description}"
    parts: list[ProgressColumn] = [TextColumn(head), BarColumn()]
    parts += [DownloadColumn(), TransferSpeedColumn()] if size else [MofNCompleteColumn()]
    parts += [TextColumn(c) for c in columns]
    parts.append(TimeElapsedColumn())
    if eta:
        parts.append(TimeRemainingColumn())
    return Progress(*parts, console=console or log_console(), disable=not enabled)
