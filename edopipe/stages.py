"""The built-in pipeline stages: adapters from `edopipe run` to each stage's library function.

Each adapter has the stage protocol of :mod:`edopipe.pipeline` (``fn(inputs, out_dir,
params)``), checks its parameters and calls one library function. Importing this module
registers them; :func:`edopipe.pipeline.run` does so itself.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.resources
import importlib.util
import os
import re
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from edopipe.errors import ConfigError, EdopipeError, PartialFailure, UsageError, choice
from edopipe.pipeline import ParamCheck, check_params, register_stage, safe_name, unknown_keys

STAGE_CODE_VERSION = "1"
_EXECUTION = ("workers", "executor")
# The episode store: everything that decides the bytes of an episode a stage reads or writes.
_SHARED = (
    "edopipe.records",
    "edopipe.episodes",
    "edopipe.io.mcapfile",
    "edopipe.io.mcaprecords",
    "edopipe.io.descriptors",
)
# Everything a trained model's numbers depend on: the model code and the kernels it compiles.
_MODEL = (
    "edopipe.model",
    "edopipe.model.config",
    "edopipe.model.edonet",
    "edopipe.model.grid",
    "edopipe.model.kernels",
)
_KERNELS = (("edopipe.model", "edge_kernels.cpp"),)
# What decides a training run's bytes, besides the model: the trainer and what it calls.
_LEARNING = (
    "edopipe.train",
    "edopipe.groundtruth",
    "edopipe.data",
    "edopipe.schedule",
    "edopipe.curves",
)


def code_version(*modules: str, resources: tuple[tuple[str, str], ...] = ()) -> str:
    """A stage's code version: its manual version plus a hash of the modules that implement it.

    Editing any of them, or any of the ``(package, file name)`` resources they load (such as
    C++ sources compiled at run time), changes the version, so a cached output is never
    reused across a code change by mistake.
    """
    h = hashlib.sha256(STAGE_CODE_VERSION.encode())
    for name in sorted({*modules, *_SHARED}):
        spec = importlib.util.find_spec(name)
        if spec is None or spec.origin is None:
            raise ConfigError(f"Cannot find the module {name} to version a stage.")
        h.update(name.encode() + b"\0" + Path(spec.origin).read_bytes())
    for package, file_name in sorted(resources):
        try:
            data = importlib.resources.files(package).joinpath(file_name).read_bytes()
        except (ModuleNotFoundError, OSError) as err:
            raise ConfigError(f"Cannot find {file_name} of {package} to version a stage.") from err
        h.update(f"{package}/{file_name}".encode() + b"\0" + data)
    return f"{STAGE_CODE_VERSION}+{h.hexdigest()[:12]}"


def _episodes(inputs: list[Path]) -> list[Path]:
    return sorted(p for p in inputs if p.suffix == ".mcap" and not p.name.startswith("."))


_SIMULATE_KEYS = {"grid", "envs", "seed", "cloud", "workers", "executor"}
_ENVIRONMENTS = ("pull", "lift", "bandage")
_INTERACTIONS = ("bandage", "lift")  # what a model trains on
_EXECUTORS = ("process", "ray", "serial")


def _checked(body: Callable[[Mapping[str, Any], str], None]) -> ParamCheck:
    """A stage's parameter check whose every message starts with the file and the stage."""

    def check(params: Mapping[str, Any], where: str) -> None:
        try:
            body(params, where)
        except ConfigError as err:
            text = str(err)
            raise type(err)(text if text.startswith(where) else f"{where}: {text}") from err

    return check


def _executor(p: Mapping[str, Any], where: str) -> None:
    if "executor" in p:
        choice(p["executor"], _EXECUTORS, "executor", where, ConfigError)


def _check_simulate(params: Mapping[str, Any], where: str) -> None:
    p = check_params(params, _SIMULATE_KEYS, "simulate", where)
    _executor(p, where)
    envs = p.get("envs", list(_ENVIRONMENTS))
    if isinstance(envs, str):
        envs = [e.strip() for e in envs.split(",")]
    if not isinstance(envs, list) or not envs:
        raise ConfigError(f"{where}: `envs` must be a list of environments, not {envs!r}.")
    for env in envs:
        choice(env, _ENVIRONMENTS, "environment", where, ConfigError)
    if not isinstance(p.get("grid", "quick"), str):
        raise ConfigError(f"{where}: `grid` must be quick, paper or a grid file name.")


def simulate_stage(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    """Pipeline stage `simulate`: a parameter grid -> simulated episodes."""
    from edopipe.simulate import simulate

    p = check_params(params, _SIMULATE_KEYS, "simulate")
    grid = p.get("grid", "quick")
    grid_files = [q for q in inputs if q.suffix == ".toml"]
    if grid_files and grid not in ("quick", "paper"):
        grid = next((q for q in grid_files if q.name == Path(str(grid)).name), grid_files[0])
    report = simulate(
        p.get("envs", ["pull", "lift", "bandage"]),
        grid,
        out_dir,
        workers=p.get("workers"),
        executor=p.get("executor", "process"),
        seed=int(p.get("seed", 0)),
        cloud=bool(p.get("cloud", False)),
    )
    report.raise_for_failures()


_INGEST_KEYS = {
    "manifest",
    "world_frame",
    "wrench_topics",
    "cloud_topic",
    "salvage",
    "workers",
    "action",
    "sensor",
    "action_tolerance_ms",
}


def _check_ingest(params: Mapping[str, Any], where: str) -> None:
    p = check_params(params, _INGEST_KEYS, "ingest", where)
    for key in ("manifest", "world_frame", "cloud_topic"):
        if key in p and not isinstance(p[key], str):
            raise ConfigError(f"{where}: `{key}` must be a string, not {p[key]!r}.")


def ingest_stage(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    """Pipeline stage `ingest`: recordings (a source folder) + a manifest -> episodes."""
    from edopipe.ingest import IngestOptions, ingest
    from edopipe.ingest.manifest import load_manifest, lookup
    from edopipe.rig import DEFAULT_ACTION_TOLERANCE_MS, ActionSpec, SensorConfig

    p = check_params(params, _INGEST_KEYS, "ingest")
    folders = [q for q in inputs if q.is_dir()]
    if len(folders) != 1:
        raise ConfigError("The ingest stage needs exactly one source folder of recordings.")
    root = folders[0]
    manifest_path = root / str(p.get("manifest", "manifest.toml"))
    table = load_manifest(manifest_path)
    sources = sorted(q for q in root.iterdir() if q != manifest_path and not q.name.startswith("."))
    options = IngestOptions(
        cloud_topic=p.get("cloud_topic"),
        wrench_topics=dict(p.get("wrench_topics", {})),
        world_frame=p.get("world_frame"),
        salvage=bool(p.get("salvage", False)),
        action=ActionSpec.parse(p["action"], "the ingest stage's action")
        if "action" in p
        else None,
        sensor=SensorConfig.parse(p.get("sensor", {}), "the ingest stage's sensor"),
        action_tolerance_ms=float(p.get("action_tolerance_ms", DEFAULT_ACTION_TOLERANCE_MS)),
    )
    report = ingest(sources, out_dir, infos=lambda s: lookup(table, s), options=options)
    if report.failed:
        raise PartialFailure(
            f"{len(report.failed)} recording(s) failed to ingest: "
            + "; ".join(f"{s.name}: {why}" for s, why in report.failed),
            [(str(s), why) for s, why in report.failed],
        )


def _episode_stage(stage: str, params_cls: Any, allowed: set[str]) -> Any:
    def fn(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
        from edopipe.process import run_stage

        p = check_params(params, allowed | set(_EXECUTION), stage)
        fields = {f.name for f in dataclasses.fields(params_cls)}
        try:
            stage_params = params_cls(**{k: v for k, v in p.items() if k in fields})
        except TypeError as err:
            raise ConfigError(f"The {stage} stage parameters are invalid: {err}.") from err
        files = _episodes(inputs)
        if not files:
            raise UsageError(f"The {stage} stage received no episodes from upstream.")
        report = run_stage(
            stage,
            files,
            out_dir,
            stage_params,
            executor=p.get("executor", "process"),
            workers=p.get("workers"),
        )
        if report.failed:
            raise PartialFailure(
                f"{len(report.failed)} episode(s) failed in {stage}: "
                + "; ".join(f"{s.name}: {why}" for s, why in report.failed),
                [(str(s), why) for s, why in report.failed],
            )

    fn.__doc__ = f"Pipeline stage `{stage}`: episodes -> episodes."
    return fn


def _episode_check(stage: str, params_cls: Any, allowed: set[str]) -> ParamCheck:
    def body(params: Mapping[str, Any], where: str) -> None:
        p = check_params(params, allowed | set(_EXECUTION), stage, where)
        _executor(p, where)
        fields = {f.name for f in dataclasses.fields(params_cls)}
        try:
            params_cls(**{k: v for k, v in p.items() if k in fields})
        except (TypeError, ValueError) as err:
            raise ConfigError(f"{where}: the {stage} stage parameters are invalid: {err}.") from err

    return _checked(body)


_TRAIN_KEYS = {
    "T",
    "epochs",
    "batch_size",
    "lr",
    "weight_decay",
    "seed",
    "device",
    "inverse",
    "os_weight",
    "threads",
    "schedule",
    "warmup_epochs",
}
# How the train stage runs its runs (never what they compute): left out of its version id.
_TRAIN_EXECUTION = ("threads", "device", "workers", "executor")
_RUN_KEYS = {"variant", "env", "name", "init_from", "freeze_adaptation", "seeds"}
_TRAIN_PARAMS = {
    *_TRAIN_KEYS,
    *_TRAIN_EXECUTION,
    "seeds",
    "variant",
    "variants",
    "env",
    "envs",
    "runs",
}
# The wall-clock time train.log gives at the end of each epoch line.
_EPOCH_TIME = re.compile(r" \(\d+(?:\.\d+)? s\)$", re.MULTILINE)


def _runs_spec(p: dict[str, Any]) -> list[dict[str, Any]]:
    """The training runs a train stage declares: one per variant x env, or an explicit list."""
    if "runs" in p:
        runs = p["runs"]
        if not isinstance(runs, list) or not all(isinstance(r, dict) for r in runs):
            raise ConfigError(
                "The train stage's `runs` must be a list of tables, e.g. "
                '[{ variant = "EDO", env = "bandage" }].'
            )
        return [dict(r) for r in runs]
    variants = p.get("variants", [p.get("variant", "EDO")])
    envs = p.get("envs", [p.get("env", "bandage")])
    return [{"variant": v, "env": e} for e in envs for v in variants]


def _run_entry(run: dict[str, Any], i: int) -> str:
    """Check one declared run (entry ``i`` of ``runs``, 1-based); its base name."""
    where = f"The train stage's run {i}"
    unknown_keys(run, _TRAIN_KEYS | _RUN_KEYS, "run", where)
    for key in ("variant", "env"):
        if key not in run:
            raise ConfigError(
                f"{where} ({run.get('name', 'unnamed')}) has no `{key}`; give every run a "
                "variant (EDO, NC, EDO1, OF, OS or OI) and an env (bandage or lift)."
            )
    variant = run["variant"]
    choice(
        variant.upper() if isinstance(variant, str) else variant,
        _variants(),
        "variant",
        where,
        ConfigError,
    )
    choice(run["env"], _INTERACTIONS, "env", where, ConfigError)
    if "schedule" in run:
        _schedule(run["schedule"], where)
    base = run.get("name") or f"{variant}-{run['env']}".lower()
    return safe_name(base, "run name", where)


def _variants() -> tuple[str, ...]:
    from edopipe.model.config import Variant

    return tuple(v.value for v in Variant)


def _schedule(value: Any, where: str) -> None:
    from edopipe.schedule import SCHEDULES

    choice(value, SCHEDULES, "lr schedule", where, ConfigError)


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


def _check_train(params: Mapping[str, Any], where: str) -> None:
    p = check_params(params, _TRAIN_PARAMS, "train", where)
    _executor(p, where)
    if "schedule" in p:
        _schedule(p["schedule"], "The train stage")
    for key in ("threads", "workers", "epochs", "batch_size", "T"):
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


@dataclass(frozen=True)
class _TrainRun:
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
    options: tuple[tuple[str, Any], ...]  # the other keywords of edopipe.train.train


@dataclass(frozen=True)
class _TrainDone:
    """What a worker reports of a finished run."""

    seconds: float
    best_epoch: int
    best_loss: float
    selection: str
    note: str | None  # the ground-truth coverage line, when the run used only part of the data


def _drop_wall_clock(run_dir: Path) -> None:
    """Keep the wall-clock times of a finished run out of the stage output's hashed files.

    train.log ends each epoch line with the epoch's wall time, and loss_curve.png plots the
    losses against it: the only bytes of a run that are not a function of its inputs. The stage
    output keeps train.log without the times and a loss curve drawn from that log (its wall-time
    panel left empty), so that its manifest, and everything downstream, is the same on every
    machine and executor. The files as train wrote them are kept beside them as ``.train.log``
    and ``.loss_curve.png``, which, hidden, no manifest or hash includes.
    """
    from edopipe.train import LOG_NAME, loss_curve_title, read_run_card

    log = run_dir / LOG_NAME
    if not log.is_file():
        return
    text = log.read_text()
    os.replace(log, run_dir / f".{LOG_NAME}")
    log.write_text(_EPOCH_TIME.sub("", text))
    curve = run_dir / "loss_curve.png"
    if not curve.is_file():
        return
    from edopipe.curves import write_loss_curve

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


def _train_run(run: _TrainRun) -> _TrainDone:
    """Train one run with ``run.threads`` torch threads (in a pool worker, Ray or in-process)."""
    import torch

    from edopipe.train import train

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
        progress=False,
        **dict(run.options),
    )
    seconds = time.perf_counter() - t0
    _drop_wall_clock(run.out_dir)
    gt = res.ground_truth
    return _TrainDone(
        seconds=seconds,
        best_epoch=res.best_epoch,
        best_loss=res.best_loss,
        selection=res.selection_split,
        note=gt.line() if gt is not None and gt.partial else None,
    )


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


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
    version id). Independent runs train side by side: ``executor = "process"`` (default) on a
    local process pool of ``workers`` processes (default: the number of cores divided by
    ``threads``), ``"ray"`` as Ray tasks (as the simulate stage does; the run folders must be on
    a file system the Ray workers share), ``"serial"`` one after another in this process. Each
    run uses ``threads`` torch threads (default 1; a run may set its own). A run with
    ``init_from`` starts once the run it starts from has finished. Every executor writes the
    same bytes: checkpoints, run cards and metrics are deterministic on the CPU, and the two
    files that hold wall-clock times are kept without them: ``train.log`` without its
    per-epoch times, ``loss_curve.png`` redrawn from that log (see :func:`_drop_wall_clock`;
    train's originals are the hidden ``.train.log`` and ``.loss_curve.png``, outside the
    manifest). One line per finished run goes to stderr.

    **Skips and failures.** A model that needs physical properties (OF, OI, a forward OS) on
    an export that records none is skipped with a printed note and listed in
    ``not_trained.json`` (with its seed), which the evaluate stage reports; a run started from
    a skipped one is skipped too. The other models still train. A run that fails does not stop
    the others, but a run started from it is not trained, and the stage then fails
    (PartialFailure) naming them all.
    """
    import torch

    from edopipe.datasets.export import read_card
    from edopipe.executors import (
        DependencyFailed,
        ExecutorKind,
        default_workers,
        executor_kind,
        run_graph,
    )
    from edopipe.groundtruth import (
        NOT_TRAINED,
        needs_ground_truth,
        records_properties,
        write_not_trained,
    )

    p = check_params(params, _TRAIN_PARAMS, "train")
    cards = [q for q in inputs if q.name == "dataset.json"]
    if len(cards) != 1:
        raise ConfigError("The train stage needs exactly one export (dataset.json) upstream.")
    dataset = cards[0].parent
    kind = executor_kind(str(p.get("executor", "process")))
    threads = _positive(p, "threads") or 1
    workers = _positive(p, "workers") or max(1, default_workers() // threads)
    seeds = _seeds(p)
    common = {k: v for k, v in p.items() if k in _TRAIN_KEYS and k != "threads"}
    has_properties = records_properties(read_card(dataset, check=False))

    declared, bases, run_seeds = _plan(p, seeds)

    tasks: list[_TrainRun] = []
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
            kw = {**common, **{k: v for k, v in run.items() if k in _TRAIN_KEYS}}
            kw["seed"] = seed
            run_threads = int(kw.pop("threads", threads))
            init = None if run.get("init_from") is None else str(run["init_from"]) + suffix
            inverse = bool(kw.get("inverse", False))
            label = _label(str(run["variant"]), inverse)
            why = None
            if not has_properties and needs_ground_truth(str(run["variant"]), inverse):
                why = f"{label} needs physical properties, and the export records none"
            elif init is not None and init not in index:
                why = f"it starts from run {init}, which was not trained"
            if why is not None:
                _say(
                    f"train: skipped run {name}: {why}; add `physical = {{...}}` to the "
                    "recordings' manifest entries and re-ingest to train it."
                )
                skipped.append(
                    {
                        "name": name,
                        "variant": str(run["variant"]).upper(),
                        "env": str(run["env"]),
                        "inverse": inverse,
                        "seed": int(kw.get("seed", 0)),
                        "label": label,
                        "reason": NOT_TRAINED,
                        "why": why,
                    }
                )
                continue
            index[name] = len(tasks)
            after.append([] if init is None else [index[init]])
            tasks.append(
                _TrainRun(
                    name=name,
                    dataset=dataset,
                    out_dir=out_dir / name,
                    variant=str(run["variant"]),
                    env=str(run["env"]),
                    init_from=None if init is None else out_dir / init,
                    freeze_adaptation=bool(run.get("freeze_adaptation", False)),
                    epochs=int(kw.pop("epochs", 100)),
                    threads=run_threads,
                    options=tuple(sorted(kw.items())),
                )
            )

    if tasks:
        n = len(tasks)
        where = (
            "one after another in this process"
            if kind is ExecutorKind.SERIAL
            else f"on {min(workers, n)} {kind.value} worker(s)"
        )
        _say(f"train: {n} run(s) {where}, {threads} torch thread(s) each")
    failed: list[tuple[str, str]] = []
    not_run: list[str] = []
    before = torch.get_num_threads()
    try:
        results = run_graph(_train_run, tasks, after, executor=kind, workers=workers)
        for k, (i, result) in enumerate(results, 1):
            name = tasks[i].name
            if isinstance(result, DependencyFailed):
                parent = tasks[result.prerequisite].name
                state = "was not trained" if parent in not_run else "failed"
                not_run.append(name)
                failed.append((name, f"it starts from run {parent}, which {state}"))
                _say(f"train: [{k}/{n}] skipped run {name}: {failed[-1][1]}")
            elif isinstance(result, BaseException):
                why = str(result) if isinstance(result, EdopipeError) else repr(result)
                failed.append((name, why))
                _say(f"train: [{k}/{n}] run {name} failed: {why}")
            else:
                if result.note is not None:
                    _say(f"train: run {name}: {result.note}")
                _say(
                    f"train: [{k}/{n}] run {name} done in {result.seconds:.1f} s: best epoch "
                    f"{result.best_epoch}, {result.selection} loss {result.best_loss:.4g}"
                )
    finally:
        torch.set_num_threads(before)  # the serial executor trains in this process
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


def _label(variant: str, inverse: bool) -> str:
    """The paper's name of a declared variant (the name as given when it is not one)."""
    from edopipe.train import display_name

    try:
        return str(display_name(variant.upper())) + (" (inverse)" if inverse else "")
    except ValueError:
        return variant


_EVALUATE_KEYS = {"split", "probe_epochs", "seed", "probe_T", "threads", "device"}


def _check_evaluate(params: Mapping[str, Any], where: str) -> None:
    check_params(params, _EVALUATE_KEYS, "evaluate", where)


def evaluate_stage(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    """Pipeline stage `evaluate`: run folders (+ their export) -> tables and figures."""
    import torch

    from edopipe.evaluate import evaluate
    from edopipe.groundtruth import NOT_TRAINED_NAME, read_not_trained

    p = check_params(params, _EVALUATE_KEYS, "evaluate")
    torch.set_num_threads(int(p.pop("threads", 1)))
    runs = sorted({q.parent for q in inputs if q.name == "run.json"})
    not_trained = [r for q in inputs if q.name == NOT_TRAINED_NAME for r in read_not_trained(q)]
    if not runs and not_trained:
        raise ConfigError(
            "The evaluate stage has no run to evaluate: the train stage skipped every one ("
            + "; ".join(f"{r.get('name')}: {r.get('why')}" for r in not_trained)
            + ")."
        )
    if not runs:
        raise ConfigError("The evaluate stage needs training runs (run.json) upstream.")
    datasets = sorted({q.parent for q in inputs if q.name == "dataset.json"})
    evaluate(runs, out_dir, dataset_dirs=datasets, not_trained=not_trained, **p)


def _register() -> None:
    from edopipe.process import ExtractParams, SmoothParams

    register_stage(
        "simulate",
        simulate_stage,
        code_version(
            "edopipe.simulate", "edopipe.sim.cloth", "edopipe.sim.envs", "edopipe.sim.grid"
        ),
        consumes=(),
        produces="episodes",
        execution_params=_EXECUTION,
        description="pybullet cloth episodes over a parameter grid",
        check=_checked(_check_simulate),
    )
    register_stage(
        "ingest",
        ingest_stage,
        code_version(
            "edopipe.ingest",
            "edopipe.ingest.base",
            "edopipe.ingest.rosbag",
            "edopipe.ingest.folder",
            "edopipe.ingest.clouds",
            "edopipe.ingest.manifest",
            "edopipe.ingest.copy",
            "edopipe.ingest.actions",
            "edopipe.ingest.compression",
            "edopipe.rig",
            "edopipe.frames",
        ),
        consumes=(),
        produces="episodes",
        execution_params=_EXECUTION,
        description="recordings -> canonical episodes",
        check=_checked(_check_ingest),
    )
    extract_fields = {f.name for f in dataclasses.fields(ExtractParams)}
    smooth_fields = {f.name for f in dataclasses.fields(SmoothParams)}
    register_stage(
        "extract-graphs",
        _episode_stage("extract-graphs", ExtractParams, extract_fields),
        code_version("edopipe.process", "edopipe.graphs", "edopipe.rig", "edopipe.frames"),
        execution_params=_EXECUTION,
        description="rows x cols graphs from meshes or clouds",
        check=_episode_check("extract-graphs", ExtractParams, extract_fields),
    )
    register_stage(
        "smooth-forces",
        _episode_stage("smooth-forces", SmoothParams, smooth_fields),
        code_version("edopipe.process", "edopipe.forces"),
        execution_params=_EXECUTION,
        description="Savitzky-Golay forces paired with the graphs",
        check=_episode_check("smooth-forces", SmoothParams, smooth_fields),
    )
    register_stage(
        "train",
        train_stage,
        code_version(*_LEARNING, *_MODEL, resources=_KERNELS),
        consumes=("dataset",),
        produces="runs",
        execution_params=_TRAIN_EXECUTION,
        description="EDO-Net and baselines trained on an export",
        check=_checked(_check_train),
    )
    register_stage(
        "evaluate",
        evaluate_stage,
        code_version(
            "edopipe.evaluate",
            "edopipe.report",
            "edopipe.floors",
            *_LEARNING,
            *_MODEL,
            resources=_KERNELS,
        ),
        consumes=("runs", "dataset"),
        produces="report",
        execution_params=("threads", "device"),
        description="the paper's tables and figures on unseen samples",
        check=_checked(_check_evaluate),
    )


_register()
