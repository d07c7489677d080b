"""The split and export stages: episodes to a split file, and episodes plus a split to an export;
their parameters are the keywords of the library functions they call."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from edopipe.errors import ConfigError
from edopipe.io.inputs import episode_files
from edopipe.pipeline.spec import (
    ParamCheck,
    check_choices,
    check_params,
    keyword_params,
    register_stage,
)
from edopipe.pipeline.stages.common import (
    STORE_KEY,
    checked,
    stage_version,
)

SPLIT_NAME = "split.json"


def _keyword_check(fn: Callable[..., Any], stage: str) -> ParamCheck:
    def body(params: Mapping[str, Any], where: str) -> None:
        if STORE_KEY in params:
            raise ConfigError(
                f"{where}: `{STORE_KEY}` is set by the pipeline (the version id of the stage's "
                "folder in the store), not by the pipeline file; remove it from [stages.params]."
            )
        declared = keyword_params(fn, skip={STORE_KEY})
        check_params(params, {p.name for p in declared}, stage, where)
        check_choices(params, declared, where)  # a closed set's typo, before any stage runs

    return checked(body)


def _keyword_check_of(stage: str) -> ParamCheck:
    """The check of split's or export's keywords, found when a pipeline is checked."""

    def check(params: Mapping[str, Any], where: str) -> None:
        _keyword_check(_function(stage), stage)(params, where)

    return check


def split_stage(
    inputs: list[Path], out_dir: Path, params: dict[str, Any], *, store_key: str | None = None
) -> None:
    """Pipeline stage `split`: episodes -> ``split.json``."""
    from edopipe.datasets import split

    _keyword_check(split, "split")(params, "The split stage")
    episodes = episode_files(inputs)
    split(episodes, out_dir / SPLIT_NAME, store_key=store_key, **params)


def export_stage(
    inputs: list[Path], out_dir: Path, params: dict[str, Any], *, store_key: str | None = None
) -> None:
    """Pipeline stage `export`: episodes + ``split.json`` -> shards and ``dataset.json``."""
    from edopipe.datasets import export

    _keyword_check(export, "export")(params, "The export stage")
    splits = [p for p in inputs if p.name == SPLIT_NAME]
    if len(splits) != 1:
        raise ConfigError(
            f"The export stage needs exactly one {SPLIT_NAME} among its inputs, got {len(splits)}; "
            "put a split stage before it."
        )
    episodes = episode_files(inputs)
    export(episodes, splits[0], out_dir, store_key=store_key, **params)


def _function(name: str) -> Callable[..., Any]:
    """``edopipe.datasets.<name>``: the library function of the stage."""
    from edopipe import datasets

    fn: Callable[..., Any] = getattr(datasets, name)
    return fn


def _library(name: str) -> str:
    """The module that defines ``edopipe.datasets.<name>``, wherever it lives."""
    return str(_function(name).__module__)


def register() -> None:
    """Register the split, export stages with the runner."""
    register_stage(
        "split",
        split_stage,
        stage_version(_library("split")),
        consumes=("episodes",),
        produces="split",
        execution_params=(),
        description="assign samples to train/val/test by sample id",
        check=_keyword_check_of("split"),
        params=lambda: keyword_params(_function("split"), skip={STORE_KEY}),
        keyed=True,
    )
    register_stage(
        "export",
        export_stage,
        stage_version(_library("export")),
        consumes=("episodes", "split"),
        produces="dataset",
        execution_params=(),
        description="Arrow IPC shards and the dataset card",
        check=_keyword_check_of("export"),
        params=lambda: keyword_params(_function("export"), skip={STORE_KEY}),
        keyed=True,
    )
