"""`edopipe crossval`: run a pipeline once per fold of a K-fold split by sample, and pool the
folds' per-cloth scores into one table over every sample (:mod:`edopipe.evaluate.crossval`).

Fold ``k`` is the pipeline itself with ``folds = K`` and ``fold = k`` added to its split stage,
run under the name ``NAME-foldKofN`` (its own ref in the store), so the stages before the split
run once and are reused by every fold, and each fold's split, export, training and evaluation
are cached versions like any other. With 40 samples and ratios 70/10/20, five folds give five
splits of 28/4/8 whose test samples together are all 40.

The output folder holds ``crossval.md`` and ``crossval.csv`` (the pooled table),
``per_cloth.csv`` (every fold's per-cloth lines), ``crossval.png`` (each sample's error) and,
written last, ``crossval.json``: the
pipeline, the folds and each fold's evaluate version, so the table says what produced it.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from edopipe.datasets.splitter import check_folds, check_ratios
from edopipe.errors import (
    ConfigError,
    CorruptFileError,
    InputError,
    OutputExistsError,
    UsageError,
)
from edopipe.evaluate.crossval import (
    ClothScore,
    Pooled,
    parse_pooled_per_cloth,
    pool,
    pooled_csv,
    pooled_figure,
    pooled_markdown,
    pooled_per_cloth_csv,
    read_fold,
)
from edopipe.io.atomic import write_bytes_atomic
from edopipe.io.jsonio import digest, dump_json, read_json
from edopipe.pipeline.file import Pipeline, load_pipeline
from edopipe.pipeline.runner import RunReport, run

CROSSVAL_SCHEMA = "edopipe.crossval"
CROSSVAL_FILES = (
    "crossval.md",
    "crossval.csv",
    "per_cloth.csv",
    "crossval.png",
    "crossval.json",
)


@dataclass(frozen=True)
class CrossValReport:
    """What :func:`cross_validate` ran and wrote."""

    pipeline: str
    out_dir: Path
    runs: tuple[RunReport, ...]
    pooled: Pooled

    @property
    def table(self) -> Path:
        """The pooled table, ``crossval.md``."""
        return self.out_dir / "crossval.md"


def fold_pipeline(pipe: Pipeline, folds: int, fold: int) -> Pipeline:
    """``pipe`` with its one split stage cutting fold ``fold`` of ``folds`` as its test split."""
    splits = [d for d in pipe.stages if d.stage == "split"]
    if len(splits) != 1:
        raise ConfigError(
            f"Cross-validation needs a pipeline with one split stage; {pipe.path} has "
            f"{len(splits)}."
        )
    d = splits[0]
    if "folds" in d.params or "fold" in d.params:
        raise ConfigError(
            f"{pipe.path}: the split stage {d.id!r} sets folds or fold itself; remove them, "
            "`edopipe crossval` sets them for each fold."
        )
    if not any(x.stage == "evaluate" for x in pipe.stages):
        raise ConfigError(
            f"{pipe.path} has no evaluate stage, so its folds would give no scores to pool; "
            "add one."
        )
    if "ratios" in d.params:
        ratios = d.params["ratios"]
        if not isinstance(ratios, list) or not all(isinstance(x, int | float) for x in ratios):
            raise ConfigError(f"{pipe.path}: the split stage's ratios must be a list of numbers.")
        check_folds(folds, fold, check_ratios(ratios))
    else:  # the default ratios depend on the episodes: the split stage checks them; here only
        # folds and fold themselves
        check_folds(folds, fold, [1.0 / folds])
    params = {**d.params, "folds": folds, "fold": fold}
    stages = tuple(replace(x, params=params) if x is d else x for x in pipe.stages)
    return replace(pipe, name=f"{pipe.name}-fold{fold}of{folds}", stages=stages)


def cross_validate(
    pipeline: str | Path,
    out: Path,
    *,
    folds: int = 5,
    store: str | Path | None = None,
    overwrite: bool = False,
    progress: Callable[[str], None] | None = None,
    scale: float = 1e3,
) -> CrossValReport:
    """Run ``pipeline`` once per fold of a ``folds``-fold split by sample and write the pooled
    scores to ``out`` (module docstring). ``scale`` multiplies the MSEs of ``crossval.md``."""
    out = Path(out)
    if isinstance(folds, bool) or not isinstance(folds, int) or folds < 2:
        raise UsageError(f"--folds must be a whole number, 2 or more, not {folds!r}.")
    taken = [n for n in CROSSVAL_FILES if (out / n).exists()]
    if taken and not overwrite:
        raise OutputExistsError(
            f"{out} already holds a cross-validation ({', '.join(taken)}); give another --out "
            "or pass --overwrite."
        )
    pipe = load_pipeline(pipeline, store=store)
    fold_pipes = [fold_pipeline(pipe, folds, k) for k in range(folds)]  # all checked first
    runs: list[RunReport] = []
    scores: list[ClothScore] = []
    evaluated: dict[int, str] = {}  # fold -> its evaluate version
    for k, fp in enumerate(fold_pipes):
        if progress:
            progress(f"fold {k} of {folds} ({fp.name})")
        report = run(fp, progress=progress)
        runs.append(report)
        ev = [s for s in report.stages if s.stage == "evaluate"][-1]
        scores += read_fold(k, ev.out_dir)
        evaluated[k] = ev.version_id
    pooled = pool(folds, scores)
    out.mkdir(parents=True, exist_ok=True)
    (out / "crossval.json").unlink(missing_ok=True)  # the record goes last: none until then
    provenance = {k: f"{fp.name}: evaluate {evaluated[k]}" for k, fp in enumerate(fold_pipes)}
    title = f"{pipe.name}: {folds}-fold cross-validation"
    files = {
        "crossval.md": pooled_markdown(pooled, title, provenance, scale).encode(),
        "crossval.csv": pooled_csv(pooled),
        "per_cloth.csv": pooled_per_cloth_csv(scores),
    }
    for name, data in files.items():
        write_bytes_atomic(out / name, data, overwrite=True)
    files["crossval.png"] = pooled_figure(pooled, out / "crossval.png").read_bytes()
    record = {
        "schema": CROSSVAL_SCHEMA,
        "pipeline": pipe.name,
        "pipeline_file": os.path.basename(pipe.path),
        "folds": folds,
        "fold_runs": [
            {"fold": k, "pipeline": fp.name, "evaluate": evaluated[k]}
            for k, fp in enumerate(fold_pipes)
        ],
        "files": {n: hashlib.sha256(data).hexdigest() for n, data in sorted(files.items())},
    }
    record["digest"] = digest(record)
    write_bytes_atomic(out / "crossval.json", dump_json(record), overwrite=True)
    return CrossValReport(pipe.name, out, tuple(runs), pooled)


def read_crossval(out_dir: Path) -> Pooled:
    """The pooled scores of a cross-validation folder, its ``crossval.json`` and its
    ``per_cloth.csv`` checked (the record's digest, the file's SHA-256) before they are read."""
    where = Path(out_dir)
    record = read_json(where / "crossval.json", "cross-validation record")
    if record.get("schema") != CROSSVAL_SCHEMA or record.get("digest") != digest(record):
        raise CorruptFileError(
            f"{where / 'crossval.json'} is not an intact cross-validation record (its schema or "
            "digest does not match); run `edopipe crossval` again with --overwrite."
        )
    folds = record.get("folds")
    sha = (record.get("files") or {}).get("per_cloth.csv")
    try:
        raw = (where / "per_cloth.csv").read_bytes()
    except FileNotFoundError as err:
        raise InputError(
            f"{where / 'per_cloth.csv'} is missing; run `edopipe crossval` again with --overwrite."
        ) from err
    if not isinstance(folds, int) or hashlib.sha256(raw).hexdigest() != sha:
        raise CorruptFileError(
            f"{where / 'per_cloth.csv'} does not match its record in crossval.json; run "
            "`edopipe crossval` again with --overwrite."
        )
    return pool(folds, parse_pooled_per_cloth(raw, str(where / "per_cloth.csv")))
