"""The train stage's per-run epoch bars, advanced from each run's metrics file."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from edopipe.pipeline.progress import METRICS_NAME, epoch_bars, shown


def test_each_run_gets_a_bar_advanced_by_its_metrics_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from edopipe.train.runs import METRICS_NAME as TRAIN_METRICS

    assert METRICS_NAME == TRAIN_METRICS  # the file train appends to every epoch
    a, b = tmp_path / "edo-bandage", tmp_path / "nc-[lift]"
    with epoch_bars([("edo-bandage", a, 3), ("nc-[lift]", b, 4)]) as finished:
        a.mkdir()
        (a / METRICS_NAME).write_text('{"epoch": 1}\n{"epoch": 2}\n{"epoch": 3}\n')
        finished(0)
        b.mkdir()
        (b / METRICS_NAME).write_text('{"epoch": 1}\n')  # a run that failed after one epoch
        finished(1)
    err = capsys.readouterr().err
    assert "train edo-bandage" in err and "3/3" in err
    assert "train nc-[lift]" in err and "1/4" in err  # the name as written, never markup


def test_the_bars_are_hidden_when_the_logger_is_quiet(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    logger = logging.getLogger("edopipe")
    level = logger.level
    logger.setLevel(logging.WARNING)
    try:
        assert not shown()
        with epoch_bars([("edo-bandage", tmp_path, 3)]) as finished:
            finished(0)
    finally:
        logger.setLevel(level)
    assert capsys.readouterr().err == ""


def test_a_line_logged_while_the_bars_are_live_is_printed_above_them(tmp_path: Path) -> None:
    import io

    from rich.console import Console

    from edopipe.cli.output import ConsoleLogHandler, configure_logging
    from edopipe.runtime.allocator import log_console

    logger = logging.getLogger("edopipe")
    saved = (logger.level, logger.propagate, list(logger.handlers))
    stream = io.StringIO()
    console = Console(file=stream, force_terminal=True, color_system=None, width=100, markup=False)
    configure_logging(console, 0, 0)  # what the command line does
    try:
        assert log_console() is console
        run = tmp_path / "edo-bandage"
        with epoch_bars([("edo-bandage", run, 3)]) as finished:
            run.mkdir()
            (run / METRICS_NAME).write_text('{"epoch": 1}\n')
            logging.getLogger("edopipe.train").info("epoch 1 of [edo-bandage] done")
            (run / METRICS_NAME).write_text('{"epoch": 1}\n{"epoch": 2}\n{"epoch": 3}\n')
            finished(0)
    finally:
        for h in [h for h in logger.handlers if isinstance(h, ConsoleLogHandler)]:
            logger.removeHandler(h)
        logger.setLevel(saved[0])
        logger.propagate = saved[1]
    text = stream.getvalue()
    line = text.index("epoch 1 of [edo-bandage] done\n")  # whole, as written, on its own line
    assert "train edo-bandage" in text[line:] and "3/3" in text[line:]  # the bar, below it


def test_without_a_console_handler_the_bars_get_a_stderr_console() -> None:
    from edopipe.runtime.allocator import log_console

    console = log_console()
    assert console.stderr
