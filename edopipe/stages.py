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
import sys
from pathlib import Path
from typing import Any

from edopipe.errors import ConfigError, PartialFailure, UsageError
from edopipe.pipeline import check_params, register_stage

STAGE_CODE_VERSION = "1"
_EXECUTION = ("workers", "executor")
# The episode store: everything that decides the bytes of an episode a stage reads or writes.
_SHARED = (
    "edopipe.records",
    "edopipe.episodes",
    "edopipe.wire",
    "edopipe.payloads",
    "edopipe.io.mcapwriter",
    "edopipe.io.mcapfile",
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


def simulate_stage(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    """Pipeline stage `simulate`: a parameter grid -> simulated episodes."""
    from edopipe.simulate import simulate

    p = check_params(params, {"grid", "envs", "seed", "cloud", "workers", "executor"}, "simulate")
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


def ingest_stage(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    """Pipeline stage `ingest`: recordings (a source folder) + a manifest -> episodes."""
    from edopipe.ingest import IngestOptions, ingest
    from edopipe.ingest.manifest import load_manifest, lookup
    from edopipe.rig import DEFAULT_ACTION_TOLERANCE_MS, ActionSpec, SensorConfig

    p = check_params(
        params,
        {
            "manifest",
            "world_frame",
            "wrench_topics",
            "cloud_topic",
            "salvage",
            "workers",
            "action",
            "sensor",
            "action_tolerance_ms",
        },
        "ingest",
    )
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
}


def _runs_spec(p: dict[str, Any]) -> list[dict[str, Any]]:
    """The training runs a train stage declares: one per variant x env, or an explicit list."""
    if "runs" in p:
        runs = p["runs"]
        if not isinstance(runs, list) or not all(isinstance(r, dict) for r in runs):
            raise ConfigError("The train stage's `runs` must be a list of tables.")
        return [dict(r) for r in runs]
    variants = p.get("variants", [p.get("variant", "EDO")])
    envs = p.get("envs", [p.get("env", "bandage")])
    return [{"variant": v, "env": e} for e in envs for v in variants]


def train_stage(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    """Pipeline stage `train`: an export -> one run folder per declared model.

    A model that needs physical properties (OF, OI, a forward OS) on an export that records none
    is skipped with a printed note and listed in ``not_trained.json``, which the evaluate stage
    reports; a run started from a skipped one is skipped too. The other models still train.
    """
    import torch

    from edopipe.datasets.export import read_card
    from edopipe.groundtruth import (
        NOT_TRAINED,
        needs_ground_truth,
        records_properties,
        write_not_trained,
    )
    from edopipe.train import train

    p = check_params(params, _TRAIN_KEYS | {"variant", "variants", "env", "envs", "runs"}, "train")
    cards = [q for q in inputs if q.name == "dataset.json"]
    if len(cards) != 1:
        raise ConfigError("The train stage needs exactly one export (dataset.json) upstream.")
    dataset = cards[0].parent
    torch.set_num_threads(int(p.pop("threads", 1)))
    common = {k: v for k, v in p.items() if k in _TRAIN_KEYS and k != "threads"}
    has_properties = records_properties(read_card(dataset, check=False))
    done: dict[str, Path] = {}
    skipped: list[dict[str, Any]] = []
    for run in _runs_spec(p):
        unknown = sorted(
            set(run) - _TRAIN_KEYS - {"variant", "env", "name", "init_from", "freeze_adaptation"}
        )
        if unknown:
            raise ConfigError(f"A train run has unknown key(s) {', '.join(unknown)}.")
        name = str(run.get("name") or f"{run['variant']}-{run['env']}".lower())
        kw = {**common, **{k: v for k, v in run.items() if k in _TRAIN_KEYS}}
        init = run.get("init_from")
        inverse = bool(kw.get("inverse", False))
        label = _label(str(run["variant"]), inverse)
        why = None
        if not has_properties and needs_ground_truth(str(run["variant"]), inverse):
            why = f"{label} needs physical properties, and the export records none"
        elif init is not None and any(s["name"] == str(init) for s in skipped):
            why = f"it starts from run {init}, which was not trained"
        if why is not None:
            print(
                f"train: skipped run {name}: {why}; add `physical = {{...}}` to the recordings' "
                "manifest entries and re-ingest to train it.",
                file=sys.stderr,
                flush=True,
            )
            skipped.append(
                {
                    "name": name,
                    "variant": str(run["variant"]).upper(),
                    "env": str(run["env"]),
                    "inverse": inverse,
                    "label": label,
                    "reason": NOT_TRAINED,
                    "why": why,
                }
            )
            continue
        if init is not None and str(init) not in done:
            raise ConfigError(f"Run {name} starts from {init!r}, which is not an earlier run.")
        res = train(
            dataset,
            out_dir / name,
            variant=str(run["variant"]),
            env=str(run["env"]),
            init_from=done[str(init)] if init is not None else None,
            freeze_adaptation=bool(run.get("freeze_adaptation", False)),
            epochs=int(kw.pop("epochs", 100)),
            progress=False,
            **kw,
        )
        if res.ground_truth is not None and res.ground_truth.partial:
            print(f"train: run {name}: {res.ground_truth.line()}", file=sys.stderr, flush=True)
        done[name] = out_dir / name
    if skipped:
        write_not_trained(out_dir, skipped)


def _label(variant: str, inverse: bool) -> str:
    """The paper's name of a declared variant (the name as given when it is not one)."""
    from edopipe.train import display_name

    try:
        return str(display_name(variant.upper())) + (" (inverse)" if inverse else "")
    except ValueError:
        return variant


def evaluate_stage(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    """Pipeline stage `evaluate`: run folders (+ their export) -> tables and figures."""
    import torch

    from edopipe.evaluate import evaluate
    from edopipe.groundtruth import NOT_TRAINED_NAME, read_not_trained

    p = check_params(
        params, {"split", "probe_epochs", "seed", "probe_T", "threads", "device"}, "evaluate"
    )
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
    )
    register_stage(
        "ingest",
        ingest_stage,
        code_version(
            "edopipe.ingest",
            "edopipe.ingest.base",
            "edopipe.ingest.rosbag",
            "edopipe.ingest.folder",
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
    )
    extract_fields = {f.name for f in dataclasses.fields(ExtractParams)}
    smooth_fields = {f.name for f in dataclasses.fields(SmoothParams)}
    register_stage(
        "extract-graphs",
        _episode_stage("extract-graphs", ExtractParams, extract_fields),
        code_version("edopipe.process", "edopipe.graphs", "edopipe.rig", "edopipe.frames"),
        execution_params=_EXECUTION,
        description="rows x cols graphs from meshes or clouds",
    )
    register_stage(
        "smooth-forces",
        _episode_stage("smooth-forces", SmoothParams, smooth_fields),
        code_version("edopipe.process", "edopipe.forces"),
        execution_params=_EXECUTION,
        description="Savitzky-Golay forces paired with the graphs",
    )
    register_stage(
        "train",
        train_stage,
        code_version(
            "edopipe.train", "edopipe.groundtruth", "edopipe.data", *_MODEL, resources=_KERNELS
        ),
        consumes=("dataset",),
        produces="runs",
        execution_params=("threads", "device"),
        description="EDO-Net and baselines trained on an export",
    )
    register_stage(
        "evaluate",
        evaluate_stage,
        code_version(
            "edopipe.evaluate",
            "edopipe.report",
            "edopipe.train",
            "edopipe.groundtruth",
            "edopipe.data",
            *_MODEL,
            resources=_KERNELS,
        ),
        consumes=("runs", "dataset"),
        produces="report",
        execution_params=("threads", "device"),
        description="the paper's tables and figures on unseen samples",
    )


_register()
