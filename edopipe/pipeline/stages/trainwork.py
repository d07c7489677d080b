"""One training run of the train stage, as a worker runs it: on a driver's export it cannot see.

The driver hands each run out as a :class:`TrainPayload` (:func:`prepare`: the export's files,
the run it starts from and, when it resumes, its own checkpoint, as bytes read on the driver
once the run it starts from has finished). The worker (:func:`train_worker`) lays them out in a
private temporary folder as the driver has them, so every relative path the run records comes
out the same, trains, and tells the driver its metrics, log and checkpoints after every epoch
(:mod:`edopipe.runtime.inbox`); the driver writes them into the stage's run folder
(:func:`write_run_files`), and the finished run's files come back with the result, the run card
last. A run folder that has its run card is finished (:func:`finished_run`); one that has a
last checkpoint resumes from it.
"""

from __future__ import annotations

import os
import re
import tempfile
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from edopipe.errors import EdopipeError, InputError
from edopipe.io.atomic import Sync, write_bytes_atomic
from edopipe.runtime.inbox import Told
from edopipe.runtime.raytasks import TaskResources
from edopipe.train.layout import (
    BEST_CHECKPOINT,
    LAST_CHECKPOINT,
    LOG_NAME,
    METRICS_NAME,
    RUN_CARD_NAME,
)

# The wall-clock time train.log gives at the end of each epoch line.
EPOCH_TIME = re.compile(r" \(\d+(?:\.\d+)? s\)$", re.MULTILINE)
_EPOCH_LINE = re.compile(r"epoch (\d+) ")


@dataclass(frozen=True)
class TrainRun:
    """One training run of the train stage, as sent to a worker (picklable)."""

    name: str
    dataset: Path
    out_dir: Path
    variant: str
    env: str
    init_from: Path | None
    freeze_adaptation: bool
    epochs: int
    threads: int
    device: str  # as the driver decided it (run_device)
    options: tuple[tuple[str, Any], ...]  # the other keywords of edopipe.train.train

    def resources(self) -> TaskResources:
        """What the run books on a Ray node: its threads, and a GPU for a CUDA run."""
        return TaskResources(cpus=self.threads, gpus=1 if self.device.startswith("cuda") else 0)


@dataclass(frozen=True)
class TrainDone:
    """What a worker reports of a finished run."""

    seconds: float
    best_epoch: int
    best_loss: float
    selection: str
    note: str | None  # the ground-truth coverage line, when the run used only part of the data
    resumed_from: int | None = None  # the epoch of the checkpoint it resumed from
    files: RunFiles = ()  # the finished run folder, from a worker


def canonical_log(text: str) -> str:
    """train.log as an uninterrupted run writes it, without its wall-clock times.

    A resumed run appends a ``resume at epoch N`` line (and its header lines again) and
    retrains from its last checkpoint, so epochs after that checkpoint may be logged twice.
    The canonical log keeps the first start's header and the last line logged for each
    epoch, in order, each without its time: the same bytes whether the run was resumed or not.
    """
    header: list[str] = []
    epochs: dict[int, str] = {}
    resumed = False
    for line in EPOCH_TIME.sub("", text).splitlines(keepends=True):
        m = _EPOCH_LINE.match(line)
        if m:
            epochs[int(m[1])] = line
        elif line.startswith("resume at epoch "):
            resumed = True
        elif not resumed and not epochs:
            header.append(line)
    return "".join(header) + "".join(epochs[e] for e in sorted(epochs))


def drop_wall_clock(run_dir: Path) -> None:
    """Keep the wall-clock times of a finished run out of the stage output's hashed files.

    train.log ends each epoch line with the epoch's wall time, and loss_curve.png plots the
    losses against it: the only bytes of a run that are not a function of its inputs. The stage
    output keeps train.log without the times (and as an uninterrupted run logs it, see
    :func:`canonical_log`) and a loss curve drawn from that log (its wall-time panel left
    empty), so that its manifest, and everything downstream, is the same on every machine and
    executor, and after a resume. The files as train wrote them are kept beside them as
    ``.train.log`` and ``.loss_curve.png``, which, hidden, no manifest or hash includes.
    """
    from edopipe.train.loop import loss_curve_title
    from edopipe.train.runs import read_run_card

    log = run_dir / LOG_NAME
    if not log.is_file():
        return
    text = log.read_text()
    os.replace(log, run_dir / f".{LOG_NAME}")
    log.write_text(canonical_log(text))
    curve = run_dir / "loss_curve.png"
    if not curve.is_file():
        return
    from edopipe.train.curves import write_loss_curve

    os.replace(curve, run_dir / f".{curve.name}")
    card = read_run_card(run_dir)
    cfg = card["config"]
    write_loss_curve(
        run_dir,
        best_epoch=int(card["metrics"]["best_epoch"]),
        selection=str(card["selection"]["split"]),
        metric=str(card["selection"]["metric"]),
        title=loss_curve_title(
            run_dir.name,
            str(cfg["variant"]),
            bool(cfg["inverse"]),
            cfg["env"],
            int(cfg["batch_size"]),
            str(cfg.get("schedule", "constant")),
        ),
    )


def train_run(
    run: TrainRun,
    *,
    resume: bool = False,
    on_epoch: Callable[[int, tuple[str, ...]], None] | None = None,
) -> TrainDone:
    """Train one run with ``run.threads`` torch threads, in the folders ``run`` names."""
    import torch

    from edopipe.train.loop import train

    torch.set_num_threads(run.threads)
    t0 = time.perf_counter()
    res = train(
        run.dataset,
        run.out_dir,
        variant=run.variant,
        env=run.env,
        init_from=run.init_from,
        freeze_adaptation=run.freeze_adaptation,
        epochs=run.epochs,
        device=run.device,
        progress=False,
        resume=resume,
        on_epoch=on_epoch,
        **dict(run.options),
    )
    seconds = time.perf_counter() - t0
    drop_wall_clock(run.out_dir)
    gt = res.ground_truth
    return TrainDone(
        seconds=seconds,
        best_epoch=res.best_epoch,
        best_loss=res.best_loss,
        selection=res.selection_split,
        note=gt.line() if gt is not None and gt.partial else None,
        resumed_from=res.resumed_from,
    )


RunFiles = tuple[tuple[str, bytes], ...]
"""Files of one run folder as (file name, bytes), in the order they are to be written."""


@dataclass(frozen=True)
class TrainPayload:
    """A run as its worker receives it: every file it reads, as bytes read on the driver.

    ``files`` are paths relative to the folder that holds the export and the stage output
    (the export's files, the run it starts from, and the run's own files when it resumes),
    so the worker lays them out as the driver has them and every relative path the run
    records (its dataset, the run it starts from) comes out the same.
    """

    run: TrainRun
    base: str  # the driver's folder the paths are relative to (for messages only)
    dataset: str
    out_dir: str
    init_from: str | None
    files: RunFiles
    resume: bool
    error: str | None = None  # why the driver could not read the files; raised by the worker


RESUME_FILES = (METRICS_NAME, LOG_NAME, BEST_CHECKPOINT, LAST_CHECKPOINT)
INIT_FILES = (RUN_CARD_NAME, BEST_CHECKPOINT)


def export_files(dataset: Path) -> list[tuple[str, bytes]]:
    """Every file of the export folder (its card, shards and manifest), read once per stage."""
    from edopipe.store.files import tree_files

    cached = EXPORT_CACHE.get(dataset)
    if cached is None:
        cached = [(rel, (dataset / rel).read_bytes()) for rel in tree_files(dataset)]
        EXPORT_CACHE.clear()
        EXPORT_CACHE[dataset] = cached
    return cached


EXPORT_CACHE: dict[Path, list[tuple[str, bytes]]] = {}


def prepare(run: TrainRun) -> TrainPayload:
    """A run as its worker receives it (:class:`TrainPayload`), made on the driver when the
    run is handed out, once the run it starts from has finished."""
    dataset, out_dir = run.dataset.resolve(), run.out_dir.resolve()
    init = run.init_from.resolve() if run.init_from is not None else None
    base = Path(os.path.commonpath([dataset, out_dir, *([init] if init else [])]))

    def rel(p: Path) -> str:
        return p.relative_to(base).as_posix()

    resume = (out_dir / LAST_CHECKPOINT).is_file()
    files: list[tuple[str, bytes]] = []
    try:
        files += [(f"{rel(dataset)}/{name}", data) for name, data in export_files(dataset)]
        if init is not None:
            files += [(f"{rel(init)}/{name}", (init / name).read_bytes()) for name in INIT_FILES]
        for name in RESUME_FILES if resume else ():
            if (out_dir / name).is_file():
                files.append((f"{rel(out_dir)}/{name}", (out_dir / name).read_bytes()))
    except OSError as err:
        return TrainPayload(
            run, str(base), rel(dataset), rel(out_dir), None, (), False,
            error=f"Cannot read {err.filename} for run {run.name} ({err.strerror or err}); "
            "check the store's files and their permissions, then run the stage again.",
        )  # fmt: skip
    return TrainPayload(
        run, str(base), rel(dataset), rel(out_dir), None if init is None else rel(init),
        tuple(files), resume,
    )  # fmt: skip


def run_files(run_dir: Path, names: Iterable[str]) -> RunFiles:
    """The named files of a worker's run folder, in the order given, those that exist."""
    return tuple((n, (run_dir / n).read_bytes()) for n in names if (run_dir / n).is_file())


def train_worker(told: Told) -> TrainDone:
    """Train one run in a private temporary folder, from the bytes the driver sent.

    After every epoch the run's metrics, log and the checkpoints just written are told to the
    driver, which writes them into the stage's run folder (progress bars and resume work
    from there); the finished run's files come back with the result. Error messages name the
    driver's folders, not the worker's copy."""
    p: TrainPayload = told.payload
    if p.error is not None:
        raise InputError(p.error)
    with tempfile.TemporaryDirectory(prefix="edopipe-train-") as tmp:
        root = Path(tmp)
        for rel, data in p.files:
            path = root / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
        run = replace(
            p.run,
            dataset=root / p.dataset,
            out_dir=root / p.out_dir,
            init_from=None if p.init_from is None else root / p.init_from,
        )
        out, name = run.out_dir, p.run.name

        def sent(epoch: int, saved: tuple[str, ...]) -> None:
            told.tell((name, run_files(out, (METRICS_NAME, LOG_NAME, *saved))))

        try:
            done = train_run(run, resume=p.resume, on_epoch=sent)
        except EdopipeError as err:
            raise type(err)(str(err).replace(tmp, p.base)) from None
        names = sorted(f.name for f in out.iterdir() if f.is_file() and f.name != RUN_CARD_NAME)
        return replace(done, files=run_files(out, [*names, RUN_CARD_NAME]))


def write_run_files(run_dir: Path, files: RunFiles) -> None:
    """Write files a worker sent into the stage's run folder, each atomically, in order.

    A name is a plain file name of the run folder, never a path that leads elsewhere."""
    run_dir.mkdir(parents=True, exist_ok=True)
    for name, data in files:
        if Path(name).name != name or name in ("", ".", ".."):
            raise InputError(
                f"A training worker sent the file {name!r} for {run_dir}, which is not a plain "
                "file name of a run folder; nothing was written under that name."
            )
        write_bytes_atomic(run_dir / name, data, overwrite=True, sync=Sync.FILE)


def finished_run(run_dir: Path) -> TrainDone | None:
    """What a run that an earlier, interrupted attempt of the stage finished reports (its run
    card, written last, is there); None when it has not finished."""
    from edopipe.train.runs import read_run_card

    if not (run_dir / RUN_CARD_NAME).is_file():
        return None
    try:
        card = read_run_card(run_dir)
        metrics = card["metrics"]
        return TrainDone(
            seconds=0.0,
            best_epoch=int(metrics["best_epoch"]),
            best_loss=float(metrics["best_loss"]),
            selection=str(card["selection"]["split"]),
            note=None,
        )
    except (EdopipeError, KeyError, TypeError, ValueError):
        return None  # trained again
