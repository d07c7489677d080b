"""The ingest stage: a folder of recordings and its manifest to canonical episodes."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from edopipe.errors import ConfigError, PartialFailure
from edopipe.pipeline.spec import FileParam, ParamFile, check_params, register_stage
from edopipe.pipeline.stages.common import (
    EXECUTION,
    checked,
    stage_version,
)
from edopipe.store.files import sha256_file

DEFAULT_MANIFEST = "manifest.toml"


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


def _recordings(sources: Sequence[Path]) -> Path:
    folders = [q for q in sources if q.is_dir()]
    if len(folders) != 1:
        raise ConfigError(
            f"The ingest stage needs exactly one source folder of recordings, not {len(folders)}; "
            "give it in `sources`."
        )
    return folders[0]


def manifest_file(value: Any, base: Path, sources: Sequence[Path]) -> ParamFile:
    """The manifest ingest's ``manifest`` names (a path inside its source folder of
    recordings), and the digest of its bytes."""
    path = _recordings(sources) / str(value)
    if not path.is_file():
        raise ConfigError(
            f"the manifest {str(value)!r} is not in the recordings folder: {path} does not "
            "exist; fix `manifest` or write the manifest there."
        )
    return ParamFile(path, str(value), sha256_file(path))


def ingest_stage(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    """Pipeline stage `ingest`: recordings (a source folder) + a manifest -> episodes."""
    from edopipe.core.rig import DEFAULT_ACTION_TOLERANCE_MS, ActionSpec, SensorConfig
    from edopipe.ingest import IngestOptions, ingest, sample_resolver

    p = check_params(params, _INGEST_KEYS, "ingest")
    root = _recordings(inputs)
    manifest_path = manifest_file(p.get("manifest", DEFAULT_MANIFEST), Path.cwd(), inputs).path
    manifest = manifest_path.resolve()
    sources = sorted(
        q for q in root.iterdir() if q.resolve() != manifest and not q.name.startswith(".")
    )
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
    infos = sample_resolver(manifest=manifest_path)
    report = ingest(sources, out_dir, infos=infos, options=options)
    if report.failed:
        raise PartialFailure(
            f"{len(report.failed)} recording(s) failed to ingest: "
            + "; ".join(f"{s.name}: {why}" for s, why in report.failed),
            [(str(s), why) for s, why in report.failed],
        )


def register() -> None:
    """Register the ingest stage with the runner."""
    register_stage(
        "ingest",
        ingest_stage,
        stage_version("edopipe.ingest", "edopipe.ingest.manifest", "edopipe.core.rig"),
        consumes=(),
        produces="episodes",
        execution_params=EXECUTION,
        description="recordings -> canonical episodes",
        check=checked(_check_ingest),
        file_params=(FileParam("manifest", manifest_file, DEFAULT_MANIFEST),),
    )
