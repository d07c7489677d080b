"""Cross-validation's scores: the ``per_cloth.csv`` of each fold's evaluation pooled into one
score per model and floor over every sample the folds tested.

A K-fold split (``split`` with ``folds`` and ``fold``, :mod:`edopipe.datasets.splitter`) tests
each sample in exactly one fold, so the folds' per-cloth scores together give each row of the
tables (a model, a floor) one MSE per sample of the whole set, from a model that never trained
on that sample. This module reads those files (each checked against its stage's manifest),
refuses folds that test one sample twice, and writes the pooled table: mean and std over the
samples, the seed std of the pooled mean where the rows ran over seeds, each fold's mean, and
each row's ratio to the best model on the samples that row scores.

The CSV reading is ours: per_cloth.csv is our own format (:data:`PER_CLOTH_HEADER`), read back
through the standard ``csv`` module with the header, every field and the file's size checked.
"""

from __future__ import annotations

import csv
import io
import math
import statistics
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from edopipe.errors import CorruptFileError, InputError
from edopipe.evaluate.report import Line, csv_bytes, plot_lines
from edopipe.evaluate.tables import PER_CLOTH_HEADER
from edopipe.store.files import MANIFEST_NAME, check_files
from edopipe.store.manifest import Manifest

MAX_PER_CLOTH_BYTES = 64 * 1024 * 1024  # about 500 000 lines: far above any evaluation's
PER_CLOTH_NAME = "per_cloth.csv"

POOLED_HEADER = (
    "table",
    "label",
    "env",
    "kind",
    "samples",
    "of",
    "mean",
    "std",
    "seeds",
    "seed_std",
    "best_model",
    "ratio_to_best",
    "fold_means",
)
POOLED_PER_CLOTH_HEADER = ("fold", "table", "label", "env", "kind", "seed", "sample_id", "mse")


@dataclass(frozen=True)
class ClothScore:
    """One line of a fold's ``per_cloth.csv``: a row's MSE on one cloth (``seed`` ``None`` for a
    seed group's mean or a floor)."""

    fold: int
    table: str
    label: str
    env: str
    kind: str
    seed: int | None
    sample_id: str
    mse: float


@dataclass(frozen=True)
class PooledRow:
    """One model or floor over every sample the folds tested."""

    table: str
    label: str
    env: str
    kind: str
    per_cloth: tuple[tuple[str, float], ...]  # (sample id, MSE), seeds averaged
    of: int  # the samples the folds tested in this table and environment
    seed_means: tuple[float, ...]  # the pooled mean of each seed, where the row ran over seeds
    fold_means: tuple[float | None, ...]  # the row's mean in each fold (None: it scored none)

    @property
    def mean(self) -> float:
        """Mean MSE over the samples this row scores."""
        return statistics.fmean(m for _, m in self.per_cloth)

    @property
    def std(self) -> float:
        """Population std of the MSE over those samples."""
        return statistics.pstdev(m for _, m in self.per_cloth)

    @property
    def seed_std(self) -> float | None:
        """Std of the pooled mean across seeds, a population std as the evaluation's own
        ``seed_std`` is; ``None`` for fewer than two seeds."""
        return statistics.pstdev(self.seed_means) if len(self.seed_means) > 1 else None

    def on(self, samples: Sequence[str]) -> float:
        """Mean MSE over ``samples`` (which this row must score)."""
        got = dict(self.per_cloth)
        return statistics.fmean(got[s] for s in samples)


@dataclass(frozen=True)
class Pooled:
    """The pooled rows of every table and environment, with what each is compared against."""

    folds: int
    rows: tuple[PooledRow, ...]

    def best_model(self, row: PooledRow) -> PooledRow | None:
        """The model of ``row``'s table and environment with the lowest pooled mean."""
        models = [
            r
            for r in self.rows
            if (r.table, r.env) == (row.table, row.env) and r.kind == "model" and r.per_cloth
        ]
        return min(models, key=lambda r: r.mean) if models else None

    def ratio_to_best(self, row: PooledRow) -> float | None:
        """``row``'s mean over the best model's, both on the samples ``row`` scores."""
        best = self.best_model(row)
        if best is None:
            return None
        mine = [s for s, _ in row.per_cloth]
        if not set(mine) <= {s for s, _ in best.per_cloth}:
            return None
        return row.on(mine) / best.on(mine)

    def get(self, table: str, label: str, env: str) -> PooledRow | None:
        """The row of that table, label and environment, if any."""
        for r in self.rows:
            if (r.table, r.label, r.env) == (table, label, env):
                return r
        return None


def read_fold(fold: int, evaluate_dir: Path) -> list[ClothScore]:
    """The cloth scores of one fold's evaluation folder, its ``per_cloth.csv`` checked against
    the folder's manifest first."""
    where = Path(evaluate_dir)
    path = where / PER_CLOTH_NAME
    manifest = Manifest.read(where / MANIFEST_NAME)
    entry = manifest.files.get(PER_CLOTH_NAME)
    if entry is None:
        raise InputError(
            f"The evaluation {where} wrote no {PER_CLOTH_NAME} (it predates per-cloth scores); "
            "run its pipeline again so that the evaluate stage writes it."
        )
    if entry.size > MAX_PER_CLOTH_BYTES:
        raise CorruptFileError(
            f"{path} is {entry.size} bytes by its manifest, more than the {MAX_PER_CLOTH_BYTES} a "
            "per-cloth table can be; the store is damaged: run `edopipe verify` on it."
        )
    problems = check_files(where, {PER_CLOTH_NAME: entry})
    if problems:
        raise CorruptFileError(
            f"{path} does not match its manifest ({'; '.join(problems)}); run the pipeline "
            "again with --force, or `edopipe verify` the store."
        )
    return parse_per_cloth(fold, path.read_bytes(), str(path))


def parse_per_cloth(fold: int, raw: bytes, where: str) -> list[ClothScore]:
    """Parse the bytes of a fold's ``per_cloth.csv``; raise CorruptFileError naming ``where``."""
    return [_score(fold, rec, n, where) for n, rec in _records(raw, where, PER_CLOTH_HEADER)]


def parse_pooled_per_cloth(raw: bytes, where: str) -> list[ClothScore]:
    """Parse the bytes of a cross-validation's ``per_cloth.csv`` (every fold's lines, with the
    fold); raise CorruptFileError naming ``where``."""
    out = []
    for n, rec in _records(raw, where, POOLED_PER_CLOTH_HEADER):
        try:
            fold = int(rec["fold"])
        except ValueError as err:
            raise CorruptFileError(f"{where}, line {n}: {err}.") from err
        out.append(_score(fold, rec, n, where))
    return out


def _records(raw: bytes, where: str, header: Sequence[str]) -> Iterator[tuple[int, dict[str, str]]]:
    """The lines of a CSV whose header must be ``header``, as (line number, fields)."""
    if len(raw) > MAX_PER_CLOTH_BYTES:
        raise CorruptFileError(
            f"{where} is {len(raw)} bytes, more than the {MAX_PER_CLOTH_BYTES} a per-cloth table "
            "can be; it is damaged or not ours."
        )
    try:
        text = raw.decode()
    except UnicodeDecodeError as err:
        raise CorruptFileError(f"{where} is not UTF-8 text ({err}).") from err
    reader = csv.reader(io.StringIO(text))
    got = tuple(next(reader, ()))
    if got != tuple(header):
        raise CorruptFileError(
            f"{where} has the header {list(got)}, not a per-cloth table's {list(header)}; it "
            "was not written by this version of edopipe."
        )
    for n, rec in enumerate(reader, 2):
        if len(rec) != len(header):
            raise CorruptFileError(
                f"{where}, line {n}: {len(rec)} fields where {len(header)} belong."
            )
        yield n, dict(zip(header, rec, strict=True))


def _score(fold: int, rec: Mapping[str, str], n: int, where: str) -> ClothScore:
    try:
        seed = int(rec["seed"]) if rec["seed"] else None
        mse = float(rec["mse"])
    except ValueError as err:
        raise CorruptFileError(f"{where}, line {n}: {err}.") from err
    if not math.isfinite(mse) or mse < 0:
        raise CorruptFileError(f"{where}, line {n}: the MSE {mse!r} is not a finite error.")
    return ClothScore(
        fold, rec["table"], rec["label"], rec["env"], rec["kind"], seed, rec["sample_id"], mse
    )


def pool(folds: int, scores: Sequence[ClothScore]) -> Pooled:
    """Pool the cloth scores of ``folds`` folds: per table, label and environment one MSE per
    sample (a seed group's mean where the row ran over seeds, else its one run's, else the mean
    of its runs). Raise InputError when two folds test one sample."""
    tested: dict[tuple[str, str], dict[str, int]] = {}
    for s in scores:
        seen = tested.setdefault((s.table, s.env), {})
        if seen.setdefault(s.sample_id, s.fold) != s.fold:
            raise InputError(
                f"Sample {s.sample_id!r} is tested in folds {seen[s.sample_id]} and {s.fold} "
                f"({s.table}, {s.env}); the folds must come from one K-fold split (the same "
                "seed and folds, fold = 0 .. K-1)."
            )
    keys = list(dict.fromkeys((s.table, s.label, s.env) for s in scores))
    rows: list[PooledRow] = []
    for key in keys:
        mine = [s for s in scores if (s.table, s.label, s.env) == key]
        groups = [s for s in mine if s.seed is None]
        picked = groups or mine
        per: dict[str, list[float]] = {}
        for s in picked:
            per.setdefault(s.sample_id, []).append(s.mse)
        per_cloth = tuple(sorted((c, statistics.fmean(v)) for c, v in per.items()))
        seeds = sorted({s.seed for s in mine if s.seed is not None})
        seed_means = _seed_means(mine, seeds, set(per))
        fold_means = tuple(_mean([s.mse for s in picked if s.fold == k]) for k in range(folds))
        rows.append(
            PooledRow(
                key[0],
                key[1],
                key[2],
                mine[0].kind,
                per_cloth,
                len(tested[(key[0], key[2])]),
                seed_means,
                fold_means,
            )
        )
    return Pooled(folds, tuple(rows))


def _mean(values: Sequence[float]) -> float | None:
    return statistics.fmean(values) if values else None


def _seed_means(
    mine: Sequence[ClothScore], seeds: Sequence[int], cloths: set[str]
) -> tuple[float, ...]:
    """Each seed's pooled mean, where every seed scored every cloth of the row (else none)."""
    out: list[float] = []
    for seed in seeds:
        got = {s.sample_id: s.mse for s in mine if s.seed == seed}
        if set(got) != cloths:
            return ()
        out.append(statistics.fmean(got.values()))
    return tuple(out) if len(out) > 1 else ()


def pooled_csv(p: Pooled) -> bytes:
    """``crossval.csv``: one line per pooled row."""
    lines = []
    for r in p.rows:
        best = p.best_model(r)
        ratio = p.ratio_to_best(r)
        lines.append(
            [
                r.table,
                r.label,
                r.env,
                r.kind,
                len(r.per_cloth),
                r.of,
                r.mean,
                r.std,
                len(r.seed_means) or "",
                r.seed_std,
                best.label if best is not None else "",
                ratio,
                ";".join("" if m is None else repr(m) for m in r.fold_means),
            ]
        )
    return csv_bytes(POOLED_HEADER, lines)


def pooled_per_cloth_csv(scores: Sequence[ClothScore]) -> bytes:
    """``per_cloth.csv`` of the cross-validation: every fold's lines, with the fold."""
    head = POOLED_PER_CLOTH_HEADER
    return csv_bytes(head, [[getattr(s, k) for k in head] for s in scores])


def pooled_markdown(p: Pooled, title: str, provenance: Mapping[int, str], scale: float) -> str:
    """``crossval.md``: per table and environment, every row's pooled mean ± std over samples
    (± seed std), its ratio to the best model and its fold means; ``provenance`` names each
    fold's evaluation."""
    sup = str.maketrans("0123456789", "⁰¹²³⁴⁵⁶⁷⁸⁹")
    unit = f"×10⁻{str(round(math.log10(scale))).translate(sup)} " if scale != 1 else ""
    out = [f"# {title}", ""]
    out.append(
        f"{p.folds}-fold cross-validation by sample: each sample is tested once, by models that "
        "did not train on it. MSE "
        f"{unit}(normalised units): mean ± std over the samples (± the seed std of the pooled "
        "mean), the row's mean over the best model's on the samples the row scores, and each "
        "fold's mean."
    )
    for table, env in dict.fromkeys((r.table, r.env) for r in p.rows):
        rows = [r for r in p.rows if (r.table, r.env) == (table, env)]
        best = p.best_model(rows[0])
        out += ["", f"## {table}, {env}", ""]
        head = "| row | samples | MSE | / " + (best.label if best else "best model") + " |"
        folds = " | ".join(f"fold {k}" for k in range(p.folds))
        out += [f"{head} {folds} |", "|---|---:|---:|---:|" + "---:|" * p.folds]
        for r in rows:
            cell = f"{r.mean * scale:.3f} ± {r.std * scale:.3f}"
            if r.seed_std is not None:
                cell += f" (± {r.seed_std * scale:.3f})"
            ratio = p.ratio_to_best(r)
            rtext = "" if ratio is None else f"{ratio:.2f}×" if ratio >= 0.01 else f"{ratio:.2g}×"
            fm = " | ".join("" if m is None else f"{m * scale:.3f}" for m in r.fold_means)
            out.append(f"| {r.label} | {len(r.per_cloth)} of {r.of} | {cell} | {rtext} | {fm} |")
    out += ["", "Folds:"]
    out += [f"- fold {k}: {provenance[k]}" for k in sorted(provenance)]
    return "\n".join(out) + "\n"


def pooled_figure(p: Pooled, path: Path) -> Path:
    """``crossval.png``: every model's and floor's MSE on each sample of the generalisation
    table, one panel per environment, the samples in id order; so that the samples that carry
    a pooled mean show."""
    rows = [r for r in p.rows if r.table == "generalisation" and r.per_cloth]
    envs = list(dict.fromkeys(r.env for r in rows))
    samples = {e: sorted({c for r in rows if r.env == e for c, _ in r.per_cloth}) for e in envs}
    panels: dict[str, list[Line]] = {}
    for k, r in enumerate(rows):
        where = {c: i for i, c in enumerate(samples[r.env])}
        x = [float(where[c]) for c, _ in r.per_cloth]
        y = [m for _, m in r.per_cloth]
        panels.setdefault(r.env, []).append(Line(x, y, r.label, r.kind == "reference", k))
    return plot_lines(
        panels,
        path,
        xlabel="sample (each tested in its fold)",
        ylabel="test MSE of δG (normalised units)",
        title=f"{p.folds}-fold cross-validation: each sample's error (models solid, floors dashed)",
        xticks=samples,
        legend_below=True,
    )
