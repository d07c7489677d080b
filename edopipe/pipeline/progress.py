"""Progress of the train stage, one bar per run, drawn with rich on stderr.

The train stage's runs may train in pool workers or on Ray, where a bar of their own would
garble the terminal. The bars are drawn here, in the process that runs the stage, from what
every run already writes: :func:`edopipe.train.train` appends one line to the run's
``metrics.jsonl`` at the end of each epoch, so counting its lines gives the epochs done, for
every executor alike. The bars are hidden when the ``edopipe`` logger is set above INFO (the
command line's ``-q``).

The bars are drawn on the console the ``edopipe`` log records are printed on
(:func:`log_console`: the command line's stderr console), so that rich prints a message
logged while the bars are live above them instead of tearing them.
"""

from __future__ import annotations

import logging
import re
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from edopipe.runtime.bars import bar
from edopipe.train.layout import LOG_NAME as LOG_FILE
from edopipe.train.layout import METRICS_NAME

_POLL_S = 0.5


def shown() -> bool:
    """Whether to draw progress: not when the ``edopipe`` logger is set above INFO."""
    root = logging.getLogger("edopipe")
    return root.level == logging.NOTSET or root.level <= logging.INFO


def _epochs_done(path: Path) -> int:
    try:
        with open(path, "rb") as f:
            return sum(chunk.count(b"\n") for chunk in iter(lambda: f.read(1 << 16), b""))
    except OSError:
        return 0  # not started yet


@contextmanager
def epoch_bars(runs: Sequence[tuple[str, Path, int]]) -> Iterator[Callable[[int], None]]:
    """One bar per run ``(name, run folder, epochs)``, advanced as its metrics file grows.

    Yields ``finished(i)``, to call when run ``i`` has returned (its bar is then completed,
    or left where it stopped when the run failed).
    """
    if not runs or not shown():
        yield lambda i: None
        return
    from rich.markup import escape

    bars = bar("train", "epochs", eta=False)
    ids = [bars.add_task(escape(name), total=epochs, start=False) for name, _, epochs in runs]
    done: set[int] = set()
    stop = threading.Event()
    lock = threading.Lock()

    def poll() -> None:
        for i, (_, folder, epochs) in enumerate(runs):
            with lock:
                if i in done:
                    continue
                n = min(_epochs_done(folder / METRICS_NAME), epochs)
                if n:
                    bars.start_task(ids[i])
                bars.update(ids[i], completed=n)

    def loop() -> None:
        while not stop.wait(_POLL_S):
            poll()

    def finished(i: int) -> None:
        with lock:
            done.add(i)
            n = min(_epochs_done(runs[i][1] / METRICS_NAME), runs[i][2])
            bars.start_task(ids[i])
            bars.update(ids[i], completed=n)
            bars.stop_task(ids[i])

    thread = threading.Thread(target=loop, name="edopipe-epoch-bars", daemon=True)
    with bars:
        thread.start()
        try:
            yield finished
        finally:
            stop.set()
            thread.join()
            poll()


_EPOCH_SECONDS = re.compile(r"^epoch \d+ .* \((\d+(?:\.\d+)?) s\)$", re.MULTILINE)


_DATAPOINTS = re.compile(r"^start: .* train=(\d+) datapoints", re.MULTILINE)


def _epoch_time(log: Path) -> tuple[float, int | None] | None:
    """The mean wall time of an epoch in a run's log as train wrote it (``.train.log``), and
    the training datapoints it went through (None where the log does not say)."""
    try:
        text = log.read_text(errors="replace")
    except OSError:
        return None
    times = [float(t) for t in _EPOCH_SECONDS.findall(text)]
    size = _DATAPOINTS.search(text)
    return (sum(times) / len(times), int(size.group(1)) if size else None) if times else None


def train_estimate(
    stage_dir: Path, runs: Sequence[tuple[str, int, int | None]], parallel: int
) -> str:
    """What a train stage is about to do, and how long it took before: the runs ``(name,
    epochs, training datapoints)``, the epochs in all, and an estimate from the wall times of
    the earlier runs of the same names in ``stage_dir`` (the store's ``train/`` folder), when
    there are any, scaled by the datapoints of each run against the earlier one's (an epoch's
    time grows with them: the same names on a larger export take longer)."""
    epochs = sum(e for _, e, _ in runs)
    text = f"{len(runs)} run(s), {epochs} epochs in all"
    logs = sorted(stage_dir.glob(f"*/*/.{LOG_FILE}"), key=lambda p: p.stat().st_mtime)
    seen = {log.parent.name: t for log in logs if (t := _epoch_time(log)) is not None}
    if not seen:
        return text + "; no earlier run in this store to estimate the time from"

    def per_epoch(earlier: tuple[float, int | None], size: int | None) -> float:
        seconds, then = earlier
        return seconds * size / then if size and then else seconds

    fallback = sum(s for s, _ in seen.values()) / len(seen)
    total = sum(
        e * (per_epoch(seen[name], size) if name in seen else fallback) for name, e, size in runs
    ) / max(1, min(parallel, len(runs)))
    known = sum(name in seen for name, _, _ in runs)
    about = f"{total:.0f} s" if total < 120 else f"{total / 60:.0f} min"
    return (
        f"{text}; about {about}, from the epoch times of the latest earlier runs in this store "
        f"({known} of the {len(runs)} by name, scaled by their datapoints; the others at "
        "their mean)"
    )
