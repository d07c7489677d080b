"""The ingest stage: a folder of recordings and its manifest to canonical episodes."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from edopipe.errors import ConfigError, PartialFailure
from edopipe.pipeline.spec import (
    FileParam,
    Param,
    ParamFile,
    check_params,
    record_params,
    register_stage,
)
from edopipe.pipeline.stages.common import checked, stage_version
from edopipe.store.files import sha256_file

DEFAULT_MANIFEST = "manifest.toml"


INGEST_EXECUTION = ("workers",)  # accepted for every stage's sake; ingest runs serially


def ingest_params() -> tuple[Param, ...]:
    """The ingest stage's parameters: its ``manifest`` and the fields of
    :class:`edopipe.ingest.IngestOptions` a pipeline sets (declared there)."""
    from edopipe.ingest.base import IngestOptions

    return (
        Param("manifest", DEFAULT_MANIFEST, "The manifest, a file in the recordings folder."),
        *record_params(IngestOptions),
    )


def ingest_keys() -> set[str]:
    """Every key of the ingest stage: its parameters and ``workers``."""
    return {p.name for p in ingest_params()} | set(INGEST_EXECUTION)


def _options(params: Mapping[str, Any], where: str) -> Any:
    """The checked :class:`edopipe.ingest.IngestOptions` of the stage's parameters."""
    from edopipe.ingest.base import IngestOptions

    p = check_params(params, ingest_keys(), "ingest", where)
    if not isinstance(p.get("manifest", DEFAULT_MANIFEST), str):
        raise ConfigError(f"{where}: `manifest` must be a string, not {p['manifest']!r}.")
    given = {k: v for k, v in p.items() if k not in ("manifest", *INGEST_EXECUTION)}
    return IngestOptions.from_params(given, where)


def _check_ingest(params: Mapping[str, Any], where: str) -> None:
    _options(params, where)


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
    from edopipe.ingest import ingest, sample_resolver
    from edopipe.ingest.run import recordings

    options = _options(params, "The ingest stage")
    p = dict(params)
    root = _recordings(inputs)
    manifest_path = manifest_file(p.get("manifest", DEFAULT_MANIFEST), Path.cwd(), inputs).path
    sources = recordings(sorted(root.iterdir()), manifest_path)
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
        execution_params=INGEST_EXECUTION,
        params=ingest_params,
        description="recordings -> canonical episodes",
        check=checked(_check_ingest),
        file_params=(FileParam("manifest", manifest_file, DEFAULT_MANIFEST),),
    )
