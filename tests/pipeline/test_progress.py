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


def test_the_train_stage_announces_its_runs_epochs_and_time(tmp_path: Path) -> None:
    from edopipe.pipeline.progress import train_estimate

    stage = tmp_path / "train"
    assert train_estimate(stage, [("edo-bandage", 30, 100)], 2) == (
        "1 run(s), 30 epochs in all; no earlier run in this store to estimate the time from"
    )
    run = stage / "0123456789abcdef" / "edo-bandage"
    run.mkdir(parents=True)
    lines = [f"epoch {i} loss 0.5 val 0.4 best 1 (2.0 s)" for i in range(1, 11)]
    head = "start: EDO env=bandage T=5 epochs=10 train=100 datapoints, selection on val\n"
    (run / ".train.log").write_text(head + "\n".join(lines) + "\n")
    text = train_estimate(stage, [("edo-bandage", 100, 100), ("nc-bandage", 50, None)], 2)
    assert text.startswith("2 run(s), 150 epochs in all; about 2 min, from the epoch times")
    assert "(1 of the 2 by name" in text
    # the same run on an export three times the size takes three times as long an epoch
    bigger = train_estimate(stage, [("edo-bandage", 100, 300)], 1)
    assert "about 10 min" in bigger, bigger
