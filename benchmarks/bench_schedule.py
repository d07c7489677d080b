"""Which lr schedule reaches the best test error per wall second (EDO-Net, sim-quick export).

The data are the export of ``pipelines/sim-quick.toml`` (12 simulated cloths on the 9 x 9
mesh, 8 x 8 graphs, split 60/20/20 by cloth: 7 train, 3 val, 2 test; 210 / 90 / 60 datapoints
per environment), built into ``data/store`` on first use by ``edopipe run ... --until export``
(a few minutes; later runs find it there). ``EDOPIPE_BENCH_SCHEDULE_DATA=synthetic`` uses the
synthetic export of ``tests/datasets/fixtures.py`` instead, and ``EDOPIPE_BENCH_SCHEDULE_DATA=``
an export folder that one.

For each batch size (8, the paper's, and 64) the trainer's epoch time is measured first (a
constant-lr run of a few epochs); then, for each wall budget, every schedule trains EDO-Net
(T = 5, lr 1e-3, weight decay 1e-5, seed 0, one CPU thread, each schedule with its default
warm-up) on bandage and on lift for the number of epochs that fills the budget, through
:func:`edopipe.train.train` as a pipeline run would. Its best checkpoint (chosen on the val
loss) is evaluated on the test split: the MSE of the normalised displacement δG, the trainer's
loss. Every schedule of a batch size runs the same epochs of the same steps, so it costs the
same; its wall time is the epochs times the median epoch time (train.log: training, the
per-epoch val evaluation and the checkpoints) of all runs of that batch size, which a busy
shared machine does not skew; the measured sums (mean of the two environments) are listed too.

It prints the table, writes its figures to ``bench_schedule.json`` (which
``benchmarks.departures`` quotes in the README) and the table into benchmarks/README.md and
docs/results.md (between ``<!-- bench:schedule -->`` and its closing marker), saves a PNG of
the test MSE against wall time per schedule and batch (``data/bench/bench_schedule.png``, or
``$EDOPIPE_BENCH_OUT``) and returns, for each cosine and onecycle run, its test MSE against
constant's at the same batch and budget (lower is better).
``EDOPIPE_BENCH_SCHEDULE_BUDGETS`` (seconds, comma separated; default 10,30,60) sets the
budgets: the default takes about 25 min on the 2-core CI machine.
``EDOPIPE_BENCH_SCHEDULE_BATCHES`` (default 8,64) and ``EDOPIPE_BENCH_SCHEDULE_SEED`` (default 0)
pick the batch sizes and the seed of every run; ``EDOPIPE_BENCH_SCHEDULE_EPOCHS`` (e.g.
``8:30:107,8:60:213``: batch:budget:epochs) fixes the epochs of a budget, to repeat a table.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from benchmarks.common import BENCH_README, REPO, Row, write_block
from edopipe.datasets.torchdata import load_split
from edopipe.train.curves import epoch_seconds
from edopipe.train.device import prepare_data
from edopipe.train.loop import train
from edopipe.train.runs import LOG_NAME, load_run
from edopipe.train.schedule import SCHEDULES, default_warmup
from edopipe.train.trainer import Trainer

ROOT = Path(__file__).resolve().parent.parent
PIPELINE = ROOT / "pipelines" / "sim-quick.toml"
BATCHES = tuple(int(b) for b in os.environ.get("EDOPIPE_BENCH_SCHEDULE_BATCHES", "8,64").split(","))
SEED = int(os.environ.get("EDOPIPE_BENCH_SCHEDULE_SEED", "0"))
# "batch:budget:epochs,...": the epochs of a budget fixed (to repeat a run with another seed)
_EPOCHS = {
    (int(b), float(s)): int(e)
    for b, s, e in (
        x.split(":") for x in os.environ.get("EDOPIPE_BENCH_SCHEDULE_EPOCHS", "").split(",") if x
    )
}
ENVS = ("bandage", "lift")
T = 5
CALIBRATION_EPOCHS = 6


@dataclass(frozen=True)
class Result:
    """One schedule, batch and budget: both environments' runs."""

    schedule: str
    batch: int
    budget: float
    epochs: int
    warmup: int
    wall: dict[str, float]  # training-epoch seconds per env
    mse: dict[str, float]  # test MSE (normalised δG) of the best-on-val checkpoint per env
    val: dict[str, float]  # its val MSE (what chose it)
    best_epoch: dict[str, int]
    epoch_secs: tuple[float, ...]  # every epoch's seconds but each run's first, both envs

    @property
    def mean_wall(self) -> float:
        return statistics.fmean(self.wall.values())

    @property
    def mean_mse(self) -> float:
        return statistics.fmean(self.mse.values())

    @property
    def mean_val(self) -> float:
        return statistics.fmean(self.val.values())


def _budgets() -> tuple[float, ...]:
    raw = os.environ.get("EDOPIPE_BENCH_SCHEDULE_BUDGETS", "10,30,60")
    return tuple(float(x) for x in raw.split(",") if x.strip())


def _export(tmp: Path) -> tuple[Path, str]:
    """The export to train on and a line that names it."""
    data = os.environ.get("EDOPIPE_BENCH_SCHEDULE_DATA", "")
    if data and data != "synthetic":
        return Path(data), f"export {Path(data).name} (given)"
    if data != "synthetic":
        from edopipe.pipeline.runner import run

        t0 = time.perf_counter()
        report = run(PIPELINE, until="export")
        out = report.output("export")
        took = time.perf_counter() - t0
        return out, f"sim-quick export {out.name} (pipeline up to export: {took:.0f} s)"
    from tests.datasets.fixtures import make_export, write_samples

    write_samples(tmp / "episodes", 20, envs=("pull", *ENVS), levels=30)
    out = make_export(tmp, 20, explore_length=30, interaction_envs=list(ENVS))
    return out, "synthetic export of tests/datasets/fixtures.py (20 cloths)"


def _train_seconds(run_dir: Path, skip_first: bool = False) -> list[float]:
    secs = epoch_seconds(run_dir / LOG_NAME)
    return [secs[e] for e in sorted(secs) if not (skip_first and e == 1)]


def _test_mse(run_dir: Path, export: Path, env: str) -> float:
    run = load_run(run_dir)
    cpu = torch.device("cpu")
    st = load_split(export, "test", env, normalised=True)
    d = prepare_data(st, indices=run.card["exploration"]["indices"], params_norm=None, device=cpu)
    return float(Trainer(run.model, run.config, d, None, cpu).evaluate(d)[0])


def _run(export: Path, out: Path, env: str, batch: int, epochs: int, schedule: str) -> None:
    train(
        export,
        out,
        variant="edo",
        env=env,
        T=T,
        epochs=epochs,
        batch_size=batch,
        schedule=schedule,
        seed=SEED,
        progress=False,
    )


def _plot(results: list[Result], typical: dict[int, float], path: Path, title: str) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.4), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(BATCHES), sharey=True, squeeze=False)[0]
    colours = {"constant": "tab:blue", "cosine": "tab:orange", "onecycle": "tab:green"}
    for ax, batch in zip(axes, BATCHES, strict=True):
        for s in SCHEDULES:
            pts = sorted(
                (r.epochs * typical[batch], r.mean_mse)
                for r in results
                if (r.schedule, r.batch) == (s, batch)
            )
            if pts:
                xs, ys = zip(*pts, strict=True)
                ax.plot(xs, ys, marker="o", color=colours[s], label=s)
        ax.set_yscale("log")
        ax.set_title(f"batch {batch}")
        ax.set_xlabel(
            f"wall time [s]: epochs x median epoch time ({typical[batch]:.3f} s at batch {batch})"
        )
        ax.grid(True, which="both", alpha=0.25)
        ax.legend(title="lr schedule")
    axes[0].set_ylabel("test MSE of normalised δG [-] (mean of bandage and lift)")
    fig.suptitle(f"{title} (seed {SEED})")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")


def _table(results: list[Result], typical: dict[int, float]) -> str:
    head = (
        "| batch | budget [s] | schedule | epochs | warm-up | wall [s] | measured wall [s] "
        "| test MSE bandage | test MSE lift | test MSE mean | val MSE mean | best epoch (b / l) |"
    )
    lines = [head, "|" + "---|" * 12]
    for r in results:
        lines.append(
            f"| {r.batch} | {r.budget:g} | {r.schedule} | {r.epochs} | {r.warmup} | "
            f"{r.epochs * typical[r.batch]:.1f} | {r.mean_wall:.1f} | {r.mse['bandage']:.4f} | "
            f"{r.mse['lift']:.4f} | {r.mean_mse:.4f} | {r.mean_val:.4f} | "
            f"{r.best_epoch['bandage']} / {r.best_epoch['lift']} |"
        )
    return "\n".join(lines)


def run() -> list[Row]:
    """Test MSE against wall time for every schedule, batch and budget."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the pipelines' train stages
    results: list[Result] = []
    try:
        with tempfile.TemporaryDirectory() as tmp_name:
            tmp = Path(tmp_name)
            export, what = _export(tmp)
            print(f"bench_schedule: {what}", file=sys.stderr, flush=True)
            per_epoch: dict[int, float] = {}
            for batch in BATCHES:
                secs: list[float] = []
                for env in ENVS:
                    out = tmp / f"calib-{batch}-{env}"
                    _run(export, out, env, batch, CALIBRATION_EPOCHS, "constant")
                    secs += _train_seconds(out, skip_first=True)
                per_epoch[batch] = statistics.median(secs)
                print(
                    f"bench_schedule: batch {batch}: {per_epoch[batch]:.3f} s per epoch",
                    file=sys.stderr,
                    flush=True,
                )
            for budget in _budgets():
                for batch in BATCHES:
                    epochs = _EPOCHS.get((batch, budget)) or max(
                        3, round(budget / per_epoch[batch])
                    )
                    for s in SCHEDULES:
                        wall, mse, val, best = {}, {}, {}, {}
                        secs = []
                        for env in ENVS:
                            out = tmp / f"{s}-{batch}-{budget:g}-{env}"
                            _run(export, out, env, batch, epochs, s)
                            wall[env] = sum(_train_seconds(out))
                            secs += _train_seconds(out, skip_first=True)
                            mse[env] = _test_mse(out, export, env)
                            metrics = load_run(out).card["metrics"]
                            val[env] = float(metrics["best_loss"])
                            best[env] = int(metrics["best_epoch"])
                        warm = default_warmup(s, epochs)
                        r = Result(
                            s, batch, budget, epochs, warm, wall, mse, val, best, tuple(secs)
                        )
                        results.append(r)
                        print(
                            f"bench_schedule: batch {batch}, {budget:g} s, {s}: {epochs} epochs "
                            f"in {r.mean_wall:.1f} s, test MSE {r.mean_mse:.4f}",
                            file=sys.stderr,
                            flush=True,
                        )
    finally:
        torch.set_num_threads(threads)
    # Every schedule of a batch size costs the same per epoch (same steps); the load of a shared
    # machine does not: the median epoch time of all runs of a batch size times the epochs is
    # the wall time a run takes on a quiet machine (the measured sums are in the table too).
    typical = {
        b: statistics.median(x for r in results if r.batch == b for x in r.epoch_secs)
        for b in BATCHES
    }
    table = _table(results, typical)
    print("\n" + table)
    for doc in (BENCH_README, REPO / "docs" / "results.md"):
        write_block(doc, "bench:schedule", table)
    bench_out = Path(os.environ.get("EDOPIPE_BENCH_OUT", ROOT / "data" / "bench"))
    png = bench_out / "bench_schedule.png"
    figures = {
        "data": what,
        "seconds_per_epoch": typical,
        "runs": [
            {
                "schedule": r.schedule,
                "batch": r.batch,
                "budget": r.budget,
                "epochs": r.epochs,
                "val": r.mean_val,
                "test": r.mean_mse,
                "best_epoch": r.best_epoch,
            }
            for r in results
        ],
    }
    bench_out.mkdir(parents=True, exist_ok=True)
    (bench_out / "bench_schedule.json").write_text(json.dumps(figures, indent=1))
    _plot(results, typical, png, f"EDO-Net on {what.split(' (')[0]}: test error against wall time")
    print(f"\nbench_schedule: figure {png}")
    rows: list[Row] = []
    for r in results:
        if r.schedule == "constant":
            continue
        ref = next(
            c for c in results if (c.schedule, c.batch, c.budget) == ("constant", r.batch, r.budget)
        )
        rows.append(
            Row(
                f"test MSE {r.schedule} vs constant lr, EDO-Net batch {r.batch}, {r.budget:g} s",
                r.mean_mse,
                ref.mean_mse,
                "test MSE",
                "reported",
                lower_is_better=True,
                note=f"{r.epochs} epochs ({r.epochs * typical[r.batch]:.0f} s), warm-up "
                f"{r.warmup}; mean of bandage and lift",
            )
        )
    return rows
