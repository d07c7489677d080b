"""The extract-graphs and smooth-forces stages: episodes to episodes, one typed record of
parameters each (:class:`edopipe.preprocess.params.ExtractParams`, ``SmoothParams``)."""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from edopipe.errors import ConfigError, PartialFailure, UsageError
from edopipe.io.inputs import episode_files
from edopipe.pipeline.spec import ParamCheck, check_params, record_params, register_stage
from edopipe.pipeline.stages.common import (
    EXECUTION,
    checked,
    stage_version,
)
from edopipe.pipeline.stages.train import check_executor

log = logging.getLogger(__name__)


def _episode_stage(stage: str, params_cls: Any, allowed: set[str]) -> Any:
    def fn(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
        from edopipe.preprocess.run import run_stage

        p = check_params(params, allowed | set(EXECUTION), stage)
        fields = {f.name for f in dataclasses.fields(params_cls)}
        try:
            stage_params = params_cls(**{k: v for k, v in p.items() if k in fields})
        except TypeError as err:
            raise ConfigError(f"The {stage} stage parameters are invalid: {err}.") from err
        files = episode_files(inputs)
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
        for line in report.notes():
            log.info(line)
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
        p = check_params(params, allowed | set(EXECUTION), stage, where)
        check_executor(p, where)
        fields = {f.name for f in dataclasses.fields(params_cls)}
        try:
            params_cls(**{k: v for k, v in p.items() if k in fields})
        except (TypeError, ValueError) as err:
            raise ConfigError(f"{where}: the {stage} stage parameters are invalid: {err}.") from err

    return checked(body)


def register() -> None:
    """Register the extract-graphs, smooth-forces stages with the runner."""
    from edopipe.preprocess.params import ExtractParams, SmoothParams

    extract_fields = {f.name for f in dataclasses.fields(ExtractParams)}
    smooth_fields = {f.name for f in dataclasses.fields(SmoothParams)}
    register_stage(
        "extract-graphs",
        _episode_stage("extract-graphs", ExtractParams, extract_fields),
        stage_version("edopipe.preprocess.run", "edopipe.preprocess.graphs"),
        execution_params=EXECUTION,
        params=lambda: record_params(ExtractParams),
        description="rows x cols graphs from meshes or clouds",
        check=_episode_check("extract-graphs", ExtractParams, extract_fields),
    )
    register_stage(
        "smooth-forces",
        _episode_stage("smooth-forces", SmoothParams, smooth_fields),
        stage_version("edopipe.preprocess.run", "edopipe.preprocess.forces"),
        execution_params=EXECUTION,
        params=lambda: record_params(SmoothParams),
        description="Savitzky-Golay forces paired with the graphs",
        check=_episode_check("smooth-forces", SmoothParams, smooth_fields),
    )
