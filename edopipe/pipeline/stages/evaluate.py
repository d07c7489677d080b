"""The evaluate stage: trained runs and their exports to the paper's tables and figures."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from edopipe.errors import ConfigError
from edopipe.evaluate.params import EVALUATE_EXECUTION, EvaluateParams
from edopipe.pipeline.progress import shown
from edopipe.pipeline.spec import check_params, record_params, register_stage
from edopipe.pipeline.stages.common import (
    checked,
    stage_version,
)


def evaluate_keys() -> set[str]:
    """The evaluate stage's keys: the fields of :class:`edopipe.evaluate.params.EvaluateParams`
    (declared there) and how it runs, ``threads`` and ``device``."""
    from edopipe.core.params import names
    from edopipe.evaluate.params import EVALUATE_EXECUTION, EvaluateParams

    return {*names(EvaluateParams), *EVALUATE_EXECUTION}


def _params(params: Mapping[str, Any], where: str) -> dict[str, Any]:
    """The stage's parameters, checked; the evaluation's as the record's fields."""
    from edopipe.core.params import build, names
    from edopipe.evaluate.params import EvaluateParams

    p = check_params(params, evaluate_keys(), "evaluate", where)
    fields = names(EvaluateParams)
    record = build(EvaluateParams, {k: v for k, v in p.items() if k in fields}, where)
    threads = p.get("threads", 1)
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ConfigError(f"{where}: `threads` must be a positive integer, not {threads!r}.")
    return {**p, **{k: getattr(record, k) for k in fields}}


def _check_evaluate(params: Mapping[str, Any], where: str) -> None:
    _params(params, where)


def evaluate_stage(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    """Pipeline stage `evaluate`: run folders (+ their export) -> tables and figures."""
    import torch

    from edopipe.evaluate.run import evaluate
    from edopipe.train.groundtruth import NOT_TRAINED_NAME, read_not_trained

    p = _params(params, "The evaluate stage")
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
    evaluate(runs, out_dir, dataset_dirs=datasets, not_trained=not_trained, progress=shown(), **p)


def register() -> None:
    """Register the evaluate stage with the runner."""
    register_stage(
        "evaluate",
        evaluate_stage,
        stage_version("edopipe.evaluate", "edopipe.train.groundtruth"),
        consumes=("runs", "dataset"),
        produces="report",
        execution_params=EVALUATE_EXECUTION,
        params=lambda: record_params(EvaluateParams),
        description="the paper's tables and figures on unseen samples",
        check=checked(_check_evaluate),
    )
