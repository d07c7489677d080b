"""The built-in pipeline stages: adapters from `edopipe run` to each stage's library function.

Each adapter has the stage protocol of :mod:`edopipe.pipeline` (``fn(inputs, out_dir,
params)``), checks its parameters and calls one library function. Importing this module
registers them; :func:`edopipe.pipeline.run` does so itself.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from edopipe.errors import ConfigError, PartialFailure, UsageError
from edopipe.pipeline import register_stage

STAGE_CODE_VERSION = "1"
_EXECUTION = ("workers", "executor")


def _episodes(inputs: list[Path]) -> list[Path]:
    return sorted(p for p in inputs if p.suffix == ".mcap" and not p.name.startswith("."))


def _take(params: dict[str, Any], allowed: set[str], stage: str) -> dict[str, Any]:
    unknown = sorted(set(params) - allowed)
    if unknown:
        raise ConfigError(
            f"The {stage} stage has unknown parameter(s) {', '.join(unknown)}; "
            f"it takes {', '.join(sorted(allowed))}."
        )
    return dict(params)


def simulate_stage(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    """Pipeline stage `simulate`: a parameter grid -> simulated episodes."""
    from edopipe.simulate import simulate

    p = _take(params, {"grid", "envs", "seed", "cloud", "workers", "executor"}, "simulate")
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

    p = _take(
        params,
        {"manifest", "world_frame", "wrench_topics", "cloud_topic", "salvage", "workers"},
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

        p = _take(params, allowed | set(_EXECUTION), stage)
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


def _register() -> None:
    from edopipe.process import ExtractParams, SmoothParams

    register_stage(
        "simulate",
        simulate_stage,
        STAGE_CODE_VERSION,
        consumes=(),
        produces="episodes",
        execution_params=_EXECUTION,
        description="pybullet cloth episodes over a parameter grid",
    )
    register_stage(
        "ingest",
        ingest_stage,
        STAGE_CODE_VERSION,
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
        STAGE_CODE_VERSION,
        execution_params=_EXECUTION,
        description="rows x cols graphs from meshes or clouds",
    )
    register_stage(
        "smooth-forces",
        _episode_stage("smooth-forces", SmoothParams, smooth_fields),
        STAGE_CODE_VERSION,
        execution_params=_EXECUTION,
        description="Savitzky-Golay forces paired with the graphs",
    )


_register()
