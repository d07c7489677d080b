"""The one look of the progress bars: title escaped, counts or bytes, elapsed and time left."""

from __future__ import annotations

import io

from rich.console import Console
from rich.markup import escape

from edopipe.runtime.bars import bar


def _drawn(**kw: object) -> str:
    out = io.StringIO()
    console = Console(file=out, width=120, force_terminal=True, color_system=None)
    title = str(kw.pop("title", "[m] train"))
    columns = tuple(kw.pop("columns", ()))  # type: ignore[call-overload]
    with bar(title, *columns, console=console, **kw) as shown:  # type: ignore[arg-type]
        task = shown.add_task(escape("t01 [[recording]]"), total=4, loss="loss 0.25")
        shown.advance(task, 3)
    return out.getvalue()


def test_a_bar_shows_its_title_and_description_as_written_with_counts_and_times() -> None:
    text = _drawn(columns=("{task.fields[loss]}",))
    assert "[m] train t01 [[recording]]" in text
    assert "3/4 loss 0.25" in text
    assert "0:00:00" in text  # elapsed (and the time left)


def test_a_size_bar_counts_bytes_and_a_disabled_bar_draws_nothing() -> None:
    assert "3/4 bytes" in _drawn(size=True)
    assert _drawn(enabled=False) == ""
