"""The train stage of a pipeline: one training run per declared model, side by side.

The adapter checks the stage's parameters (every ``runs`` entry), plans the runs (seeds, runs
started from other runs, models the export cannot train) and trains them through
:func:`edopipe.runtime.executors.run_graph`. While they train it draws one progress bar per run on
stderr, advanced from the run's ``metrics.jsonl``, which :func:`edopipe.train.train` appends to
at the end of every epoch: that works the same for runs in this process, in pool workers or on
Ray, without a channel from the workers.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from edopipe.core.choices import EXECUTORS, INTERACTIONS
from edopipe.errors import ConfigError, EdopipeError, PartialFailure, choice
from edopipe.io.atomic import fsync_dir
from edopipe.pipeline.progress import epoch_bars, train_estimate
from edopipe.pipeline.spec import (
    NO_DEFAULT,
    Param,
    check_choices,
    check_params,
    record_params,
    register_stage,
    unknown_keys,
)
from edopipe.pipeline.stages import trainwork
from edopipe.pipeline.stages.common import (
    checked,
    stage_version,
)
from edopipe.pipeline.stages.traindevice import run_device, train_identity
from edopipe.store.layout import safe_name
from edopipe.train.layout import (
    LAST_CHECKPOINT,
)

log = logging.getLogger(__name__)


def check_executor(p: Mapping[str, Any], where: str) -> None:
    """Refuse an ``executor`` parameter that is not one of :data:`EXECUTORS`."""
    if "executor" in p:
        choice(p["executor"], EXECUTORS, "executor", where, ConfigError)


# How the train stage runs its runs (never what they compute): left out of its version id.
TRAIN_EXECUTION = ("threads", "device", "workers", "executor")
_RUN_KEYS = {"variant", "env", "name", "init_from", "freeze_adaptation", "seeds"}
_STAGE_KEYS = {"seeds", "variant", "variants", "env", "envs", "runs"}


def _train_keys() -> set[str]:
    """The keys of one run's training: the hyperparameters of
    :class:`edopipe.train.params.TrainParams` (imported when a train stage is checked, so that
    registering the stages loads no torch), and the run's device and threads."""
    from edopipe.train.params import TRAIN_PARAMS

    return {*TRAIN_PARAMS, "device", "threads"}


def _stage_keys() -> set[str]:
    """Every key of the train stage's parameters."""
    return {*_train_keys(), *TRAIN_EXECUTION, *_STAGE_KEYS}


def train_params() -> tuple[Param, ...]:
    """The train stage's parameters: the runs it trains (one per variant x env, or the tables
    of ``runs``), the seeds, and the hyperparameters of :class:`edopipe.train.params.TrainParams`
    (declared there) that every run shares unless its table sets its own."""
    from edopipe.train.params import TrainParams

    return (
        Param("variants", ["EDO"], "The model variants: one run per variant and env."),
        Param("variant", "EDO", "One model variant (instead of `variants`)."),
        Param("envs", ["bandage"], "The interaction environments: bandage and/or lift."),
        Param("env", "bandage", "One environment (instead of `envs`)."),
        Param("runs", NO_DEFAULT, "A list of run tables (variant, env, name, ...), instead."),
        Param("seeds", NO_DEFAULT, "Seeds: every run trains once per seed."),
        *record_params(TrainParams),
    )


def _runs_spec(p: dict[str, Any]) -> list[dict[str, Any]]:
    """The training runs a train stage declares: one per variant x env, or an explicit list."""
    if "runs" in p:
        runs = p["runs"]
        if not isinstance(runs, list) or not all(isinstance(r, dict) for r in runs):
            raise ConfigError(
                "The train stage's `runs` must be a list of tables, e.g. "
                '[{ variant = "EDO", env = "bandage" }].'
            )
        declared = [dict(r) for r in runs]
    else:
        variants = p.get("variants", [p.get("variant", "EDO")])
        envs = p.get("envs", [p.get("env", "bandage")])
        declared = [{"variant": v, "env": e} for e in envs for v in variants]
    for i, r in enumerate(declared, 1):  # the paper's names too: EDO-Net is EDO
        if "variant" in r:
            r["variant"] = _variant(r["variant"], f"The train stage's run {i}")
    return declared


def _run_entry(run: dict[str, Any], i: int) -> str:
    """Check one declared run (entry ``i`` of ``runs``, 1-based); its base name."""
    where = f"The train stage's run {i}"
    unknown_keys(run, _train_keys() | _RUN_KEYS, "run", where)
    for key in ("variant", "env"):
        if key not in run:
            raise ConfigError(
                f"{where} ({run.get('name', 'unnamed')}) has no `{key}`; give every run a "
                "variant (EDO, NC, EDO1, OF, OS or OI) and an env (bandage or lift)."
            )
    variant = _variant(run["variant"], where)
    choice(run["env"], INTERACTIONS, "env", where, ConfigError)
    _closed_sets(run, where)
    base = run.get("name") or f"{variant}-{run['env']}".lower()
    return safe_name(base, "run name", where)


def _variant(name: Any, where: str) -> str:
    """The variant's value (EDO for ``EDO-Net`` or ``edo``); ConfigError naming the names."""
    from edopipe.model.config import Variant

    return Variant.parse(name, where, ConfigError).value


def _closed_sets(p: Mapping[str, Any], where: str) -> None:
    """Refuse a closed-set hyperparameter (a schedule, an observation rule, a T sampling, an
    observation scale: the Enums :class:`edopipe.train.params.TrainParams` annotates them
    with) that is not one of its names, and an ``explore_forces`` that is not a bool."""
    from edopipe.train.params import TrainParams

    check_choices(p, record_params(TrainParams), where)
    if "explore_forces" in p and not isinstance(p["explore_forces"], bool):
        raise ConfigError(
            f"{where}: explore_forces must be true or false, not {p['explore_forces']!r}."
        )


def _plan(
    p: dict[str, Any], seeds: list[int] | None
) -> tuple[list[dict[str, Any]], list[str], list[list[int]]]:
    """The declared runs, their base names and the seeds each trains, checked."""
    declared = _runs_spec(p)
    bases: list[str] = []
    run_seeds: list[list[int]] = []  # the seeds each declared run trains, in order
    for i, run in enumerate(declared, 1):
        base = _run_entry(run, i)
        init = run.get("init_from")
        if init is not None and str(init) not in bases:
            raise ConfigError(f"Run {base} starts from {init!r}, which is not an earlier run.")
        if seeds is not None and ("seed" in run or "seeds" in run):
            raise ConfigError(
                f"Run {base} gives its own seed(s), but the train stage lists `seeds`; drop one."
            )
        own = _seeds(run, f"Run {base}")
        fallback = [int(run.get("seed", p.get("seed", 0)))]
        plan = own or seeds or fallback
        if init is not None:
            parent = run_seeds[bases.index(str(init))]
            if parent[: len(plan)] != plan:
                raise ConfigError(
                    f"Run {base} trains seed(s) {plan} but starts from run {init}, which trains "
                    f"{parent}; a run that starts from another trains its seeds, or the first "
                    "of them, in the same order."
                )
        run_seeds.append(plan)
        bases.append(base)
    return declared, bases, run_seeds


def check_train(params: Mapping[str, Any], where: str) -> None:
    p = check_params(params, _stage_keys(), "train", where)
    check_executor(p, where)
    _closed_sets(p, "The train stage")
    for key in ("threads", "workers", "epochs", "batch_size", "T", "T_max"):
        _positive(p, key)
    _plan(p, _seeds(p))


def _positive(p: dict[str, Any], key: str) -> int | None:
    value = p.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"The train stage's `{key}` must be a positive integer, not {value!r}.")
    return value


def _seeds(p: dict[str, Any], where: str = "The train stage") -> list[int] | None:
    """The `seeds` of the stage (or of one run, `where`), checked; None when it gives none."""
    if "seeds" not in p:
        return None
    seeds = p["seeds"]
    if (
        not isinstance(seeds, list)
        or not seeds
        or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)
    ):
        raise ConfigError(f"{where}'s `seeds` must be a list of integers, not {seeds!r}.")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"{where}'s `seeds` lists a seed twice ({seeds}).")
    if "seed" in p:
        raise ConfigError(
            f"{where} gives both `seed` and `seeds`; keep `seeds` (its first seed "
            "trains the run without a name suffix)."
        )
    return list(seeds)


def train_stage(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    """Pipeline stage `train`: an export -> one run folder per declared model.

    **Runs.** ``runs`` lists tables (variant, env, and optionally name, init_from,
    freeze_adaptation and any training key); without it every ``variants`` x ``envs`` pair is
    a run. A run's folder is its ``name``, by default ``<variant>-<env>`` in lower case
    (``edo-bandage``).

    **Seeds.** ``seeds = [0, 1, 2]`` (default: the single ``seed``, 0 unless given; a stage
    gives one or the other, and its runs then give no ``seed`` of their own) trains every run
    once per seed. The runs of the first seed keep their names; those of every other seed ``s``
    are named ``<name>-s<s>`` with the seed's value (``edo-bandage-s1``, ``edo-b2l-s2``), and
    their run cards record the seed (``config.seed``). A run may list its own ``seeds`` instead
    (when the stage lists none), to repeat only the headline rows of a table. A run with
    ``init_from`` starts from the run of the same seed: ``edo-b2l-s1`` from ``edo-bandage-s1``;
    it trains the seeds of the run it starts from, or the first of them.

    **Execution** (``executor``, ``workers``, ``threads``, ``device``: not part of the stage's
    version id, but for a run on a GPU, whose floats differ from the CPU's: see
    :func:`train_identity`; ``device = "auto"`` is decided on the driver, :func:`run_device`).
    Independent runs train side by side: ``executor = "process"`` (default) on a
    local process pool of ``workers`` processes (default: the number of cores divided by
    ``threads``), ``"ray"`` as Ray tasks that book ``threads`` CPUs and, on CUDA, one GPU
    each (as the simulate stage does), ``"serial"`` one after another in this process.
    **Workers share no disk with the driver**: a worker receives the export's files (and the
    run it starts from, and its own checkpoint when it resumes) as bytes read on the driver
    when the run is handed out, trains in a private temporary folder, and tells the driver
    its metrics, log and checkpoints after every epoch (:mod:`edopipe.runtime.inbox`), which
    the driver writes into the run's folder; the finished run's files come back with its
    result, the run card written last. **Resume**: the runner keeps the stage's unfinished
    output when it is interrupted (a killed driver, a failed run), and the next attempt keeps
    every run that had finished, resumes each one that had a checkpoint from it, and trains
    the others; the bytes are those of an uninterrupted attempt. Each
    run uses ``threads`` torch threads (default 1; a run may set its own). A run with
    ``init_from`` starts once the run it starts from has finished. Every executor writes the
    same bytes: checkpoints, run cards and metrics are deterministic on the CPU, and the two
    files that hold wall-clock times are kept without them: ``train.log`` without its
    per-epoch times, ``loss_curve.png`` redrawn from that log (see
    :func:`~edopipe.pipeline.stages.trainwork.drop_wall_clock`;
    train's originals are the hidden ``.train.log`` and ``.loss_curve.png``, outside the
    manifest). Every run has a progress bar of its epochs on stderr
    (:mod:`edopipe.pipeline.progress`),
    and one line per finished run is logged (logger ``edopipe.pipeline.stages.train``).

    **Skips and failures.** A model that needs physical properties (OF, OI, a forward OS) on
    an export that records none is skipped with a logged warning and listed in
    ``not_trained.json`` (with its seed), which the evaluate stage reports; a run started from
    a skipped one is skipped too. The other models still train. A run that fails does not stop
    the others, but a run started from it is not trained, and the stage then fails
    (PartialFailure) naming them all.
    """
    from edopipe.runtime.executors import default_workers, executor_kind
    from edopipe.train.groundtruth import write_not_trained

    p = check_params(params, _stage_keys(), "train")
    cards = [q for q in inputs if q.name == "dataset.json"]
    if len(cards) != 1:
        raise ConfigError("The train stage needs exactly one export (dataset.json) upstream.")
    kind = executor_kind(str(p.get("executor", "process")))
    threads = _positive(p, "threads") or 1
    workers = _positive(p, "workers") or max(1, default_workers() // threads)
    tasks, after, skipped = _runs_to_train(p, cards[0].parent, out_dir, threads)
    failed, not_run = _train_all(tasks, after, kind, workers, threads)
    if failed:
        errors = [f for f in failed if f[0] not in not_run]
        raise PartialFailure(
            f"{len(errors)} of {len(tasks)} training run(s) failed"
            + (f" and {len(not_run)} that start from them were not trained" if not_run else "")
            + ": "
            + "; ".join(f"{name}: {why}" for name, why in failed),
            failed,
        )
    if skipped:
        write_not_trained(out_dir, skipped)


def _runs_to_train(
    p: dict[str, Any], dataset: Path, out_dir: Path, threads: int
) -> tuple[list[trainwork.TrainRun], list[list[int]], list[dict[str, Any]]]:
    """Every declared run of every seed, named, as a task with the tasks it starts from; and
    the runs skipped (a model that needs physical properties the export lacks, or a run that
    starts from a skipped one), as ``not_trained.json`` entries."""
    from edopipe.datasets import read_card
    from edopipe.train.groundtruth import records_properties
    from edopipe.train.params import train_default

    keys = _train_keys()
    common = {k: v for k, v in p.items() if k in keys and k != "threads"}
    has_properties = records_properties(read_card(dataset, check=False))
    _closed_sets(p, "The train stage")
    declared, bases, run_seeds = _plan(p, _seeds(p))
    tasks: list[trainwork.TrainRun] = []
    after: list[list[int]] = []
    index: dict[str, int] = {}  # task index by run name
    skipped: list[dict[str, Any]] = []
    names: set[str] = set()
    for k in range(max(len(plan) for plan in run_seeds)):
        for run, base, plan in zip(declared, bases, run_seeds, strict=True):
            if k >= len(plan):
                continue
            seed = plan[k]
            suffix = "" if k == 0 else f"-s{seed}"
            name = base + suffix
            if name in names:
                raise ConfigError(
                    f"Two train runs are named {name}; give them distinct names (runs of seed "
                    f"s after the first are named <name>-s<s>)."
                )
            names.add(name)
            kw = {**common, **{k: v for k, v in run.items() if k in keys}, "seed": seed}
            init = None if run.get("init_from") is None else str(run["init_from"]) + suffix
            why = _skip_reason(run, kw, init, index, has_properties)
            if why is not None:
                skipped.append(_skipped(name, run, kw, why))
                continue
            index[name] = len(tasks)
            after.append([] if init is None else [index[init]])
            run_threads = int(kw.pop("threads", threads))
            device = run_device(kw.pop("device", "auto"))
            tasks.append(
                trainwork.TrainRun(
                    name=name,
                    dataset=dataset,
                    out_dir=out_dir / name,
                    variant=str(run["variant"]),
                    env=str(run["env"]),
                    init_from=None if init is None else out_dir / init,
                    freeze_adaptation=bool(run.get("freeze_adaptation", False)),
                    epochs=int(kw.pop("epochs", train_default("epochs"))),
                    threads=run_threads,
                    device=device,
                    options=tuple(sorted(kw.items())),
                )
            )
    return tasks, after, skipped


def _skip_reason(
    run: dict[str, Any],
    kw: dict[str, Any],
    init: str | None,
    trained: Mapping[str, int],
    has_properties: bool,
) -> str | None:
    """Why a run cannot train on this export (None when it can)."""
    from edopipe.train.groundtruth import needs_ground_truth

    inverse = bool(kw.get("inverse", False))
    if not has_properties and needs_ground_truth(str(run["variant"]), inverse):
        label = _label(str(run["variant"]), inverse)
        return f"{label} needs physical properties, and the export records none"
    if init is not None and init not in trained:
        return f"it starts from run {init}, which was not trained"
    return None


def _skipped(name: str, run: dict[str, Any], kw: dict[str, Any], why: str) -> dict[str, Any]:
    """Log a skipped run and give its ``not_trained.json`` entry."""
    from edopipe.train.groundtruth import NOT_TRAINED

    log.warning(
        f"train: skipped run {name}: {why}; add `physical = {{...}}` to the "
        "recordings' manifest entries and re-ingest to train it."
    )
    inverse = bool(kw.get("inverse", False))
    return {
        "name": name,
        "variant": str(run["variant"]).upper(),
        "env": str(run["env"]),
        "inverse": inverse,
        "seed": int(kw.get("seed", 0)),
        "label": _label(str(run["variant"]), inverse),
        "reason": NOT_TRAINED,
        "why": why,
    }


def _train_datapoints(dataset: Path, env: str) -> int | None:
    """The training datapoints of ``env`` in the export (its card), for the time estimate."""
    from edopipe.datasets import read_card

    try:
        counts = read_card(dataset, check=False).splits["train"]["counts"]["by_environment"]
        return int(counts[env])
    except (EdopipeError, KeyError, TypeError, ValueError):
        return None


def _train_all(
    tasks: list[trainwork.TrainRun], after: list[list[int]], kind: Any, workers: int, threads: int
) -> tuple[list[tuple[str, str]], list[str]]:
    """Train the tasks on the executor, each after the ones it starts from, with a progress bar
    per run and a line per finished run; the failed runs (name, why) and those not run.

    Runs an interrupted attempt of the stage finished are kept; one it left with a checkpoint
    resumes from it (the runner keeps a train stage's unfinished output for that)."""
    import torch

    from edopipe.runtime.executors import DependencyFailed, ExecutorKind, run_graph

    n = len(tasks)
    kept = {
        i: done
        for i, t in enumerate(tasks)
        if (done := trainwork.finished_run(t.out_dir)) is not None
    }
    for i, t in enumerate(tasks):
        if i not in kept and t.out_dir.exists() and not (t.out_dir / LAST_CHECKPOINT).is_file():
            shutil.rmtree(t.out_dir)  # nothing to resume from: start it afresh
    todo = [i for i in range(n) if i not in kept]
    if tasks:
        where = (
            "one after another in this process"
            if kind is ExecutorKind.SERIAL
            else f"on {min(workers, max(1, len(todo)))} {kind.value} worker(s)"
        )
        log.info(f"train: {n} run(s) {where}, {threads} torch thread(s) each")
        if kept:
            log.info(f"train: {len(kept)} run(s) kept from an interrupted attempt of the stage")
        parallel = 1 if kind is ExecutorKind.SERIAL else workers
        plan = [(tasks[i].name, tasks[i].epochs, _train_datapoints(tasks[i].dataset, tasks[i].env))
                for i in todo]  # fmt: skip
        if plan:
            log.info(f"train: {train_estimate(tasks[0].out_dir.parent.parent, plan, parallel)}")
    failed: list[tuple[str, str]] = []
    not_run: list[str] = []
    before = torch.get_num_threads()
    index = {i: k for k, i in enumerate(todo)}  # a task's index among those to run
    out_dirs = {t.name: t.out_dir for t in tasks}

    def received(message: Any) -> None:  # a worker's files of one epoch
        name, files = message
        if name not in out_dirs:
            log.warning(f"train: a worker sent files for {name!r}, which is no run; ignored")
            return
        trainwork.write_run_files(out_dirs[name], files)

    try:
        with epoch_bars([(t.name, t.out_dir, t.epochs) for t in tasks]) as finished:
            for i, done in kept.items():
                finished(i)
                log.info(f"train: run {tasks[i].name} kept: best epoch {done.best_epoch}")
            results = run_graph(
                trainwork.train_worker,
                [tasks[i] for i in todo],
                [[index[j] for j in after[i] if j in index] for i in todo],
                executor=kind,
                workers=workers,
                resources=[tasks[i].resources() for i in todo],
                prepare=trainwork.prepare,
                listen=received,
            )
            for k, (j, result) in enumerate(results, 1):
                i = todo[j]
                name = tasks[i].name
                if isinstance(result, trainwork.TrainDone):
                    try:
                        trainwork.write_run_files(tasks[i].out_dir, result.files)
                        fsync_dir(tasks[i].out_dir)
                    except (OSError, EdopipeError) as err:
                        result = err
                finished(i)
                if isinstance(result, DependencyFailed):
                    parent = tasks[todo[result.prerequisite]].name
                    state = "was not trained" if parent in not_run else "failed"
                    not_run.append(name)
                    failed.append((name, f"it starts from run {parent}, which {state}"))
                    log.warning(f"train: [{k}/{len(todo)}] skipped run {name}: {failed[-1][1]}")
                elif isinstance(result, BaseException):
                    why = str(result) if isinstance(result, EdopipeError) else repr(result)
                    failed.append((name, why))
                    log.error(f"train: [{k}/{len(todo)}] run {name} failed: {why}")
                else:
                    if result.note is not None:
                        log.info(f"train: run {name}: {result.note}")
                    again = (
                        f" (resumed from epoch {result.resumed_from})"
                        if result.resumed_from is not None
                        else ""
                    )
                    log.info(
                        f"train: [{k}/{len(todo)}] run {name} done in {result.seconds:.1f} s"
                        f"{again}: best epoch {result.best_epoch}, {result.selection} loss "
                        f"{result.best_loss:.4g}"
                    )
    finally:
        torch.set_num_threads(before)  # the serial executor trains in this process
        trainwork.EXPORT_CACHE.clear()
    return failed, not_run


def _label(variant: str, inverse: bool) -> str:
    """The paper's name of a declared variant (the name as given when it is not one)."""
    from edopipe.train.config import display_name

    try:
        return str(display_name(variant.upper())) + (" (inverse)" if inverse else "")
    except ValueError:
        return variant


def register() -> None:
    """Register the train stage with the runner."""
    register_stage(
        "train",
        train_stage,
        stage_version("edopipe.train", "edopipe.train.groundtruth", "edopipe.train.curves"),
        consumes=("dataset",),
        produces="runs",
        execution_params=TRAIN_EXECUTION,
        params=train_params,
        identity=train_identity,
        resumable=True,
        description="EDO-Net and baselines trained on an export",
        check=checked(check_train),
    )
