"""The report's tables: rows per run, groups of seeds, labels, Markdown pivots and CSVs.

:class:`Tables` collects what :func:`edopipe.evaluate.evaluate` writes: each call of
:meth:`Tables.emit` writes one table (``<name>.md`` and ``<name>.csv``, models then the
reference floors of its columns) and keeps its rows for ``results.csv`` and ``report.md``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from edopipe.evaluate.report import csv_bytes, markdown_table, mean_std, seed_spread, write_text
from edopipe.evaluate.scoring import Data, Floor, Run, score_floors, spread
from edopipe.model import Variant
from edopipe.train.config import display_name

__all__ = [
    "CSV_HEADER",
    "FLOORS_PURPOSE",
    "FORWARD_ORDER",
    "FORWARD_SCALE",
    "INVERSE_ORDER",
    "PER_CLOTH_HEADER",
    "Line",
    "ResultRow",
    "Scored",
    "Tables",
    "b2l_key",
    "b2l_row",
    "column_name",
    "csv_rows",
    "ordered",
    "per_cloth_rows",
    "seed_lines",
]

FORWARD_ORDER = ("NC", "EDO1", "EDO", "OS", "OF")
INVERSE_ORDER = ("NC", "EDO1", "EDO", "OS", "OI")
FORWARD_SCALE = 1e3  # forward MSEs are shown x 10^-3, as in the paper


@dataclass(frozen=True)
class ResultRow:
    """One test MSE in one table: mean and std across test samples.

    A run's row (``kind`` model, its ``seed``), a group of runs that differ only by their seed
    (``kind`` model, ``seed`` None, ``seeds`` > 1, ``seed_std``), or a reference floor (``kind``
    reference, ``variant`` the floor's key, no run, T or selection).
    """

    table: str  # generalisation, bandage2lifting or inverse
    label: str
    variant: str
    env: str
    dataset_version: str
    run: str  # the run folder's name (the runs joined by ';' for a group of seeds)
    T: int | None
    split: str
    samples: int
    mean: float
    std: float
    selection: str  # the split the run's best checkpoint was chosen on
    samples_of: int | None = None  # the split's cloths, when only those with properties count
    kind: str = "model"  # model or reference
    seed: int | None = None  # the run's training seed (None for a group and a floor)
    seeds: int = 1  # runs in the row
    seed_std: float | None = None  # std across seeds of the runs' means (a group only)
    # (sample id, MSE) of every cloth scored, in the split's order (``per_cloth.csv``)
    per_cloth: tuple[tuple[str, float], ...] = ()

    @property
    def cloths(self) -> tuple[str, ...]:
        """The sample ids of the cloths this row's mean is over."""
        return tuple(c for c, _ in self.per_cloth)


@dataclass(frozen=True)
class Scored:
    """A run's row in one table (its per-cloth MSEs are the row's ``per_cloth``)."""

    run: Run
    row: ResultRow

    @property
    def per(self) -> Tensor:
        """The row's per-cloth MSEs, (cloths,) float64."""
        return torch.tensor([m for _, m in self.row.per_cloth], dtype=torch.float64)


@dataclass(frozen=True)
class Line:
    """One table row: what is shown, and what the CSVs get for it (runs, then their group)."""

    shown: ResultRow
    runs: tuple[ResultRow, ...]
    group: ResultRow | None = None


def _seed_key(e: Scored) -> str:
    """What runs that differ only by their seed share: the config but the seed (and the names
    of the runs they start from), the table's label, the role and the dataset."""
    cfg = dict(e.run.cfg.to_dict())
    cfg.pop("seed", None)
    init = cfg.get("init_from")
    if init:
        cfg["init_from"] = {k: init.get(k) for k in ("variant", "env", "dataset_version")}
    key = [e.row.table, e.row.label, e.row.env, e.run.role, e.row.dataset_version, cfg]
    return json.dumps(key, sort_keys=True, default=str)


def seed_lines(entries: Sequence[Scored]) -> list[Line]:
    """Table rows of scored runs: runs that differ only by their (distinct) seeds are one row."""
    groups: dict[str, list[Scored]] = {}
    for e in entries:
        groups.setdefault(_seed_key(e), []).append(e)
    out: list[Line] = []
    for members in groups.values():
        members = sorted(members, key=lambda e: (e.run.cfg.seed, e.row.run))
        seeds = [m.run.cfg.seed for m in members]
        same_cloths = len({m.row.cloths for m in members}) == 1
        if len(members) == 1 or len(set(seeds)) != len(seeds) or not same_cloths:
            out.extend(Line(m.row, (m.row,)) for m in members)
            continue
        per = torch.stack([m.per for m in members]).mean(0)
        mean, std = spread(per)
        means = torch.tensor([m.row.mean for m in members], dtype=torch.float64)
        group = replace(
            members[0].row,
            run=";".join(m.row.run for m in members),
            mean=mean,
            std=std,
            seed=None,
            seeds=len(members),
            seed_std=float(means.std(unbiased=False)),
            per_cloth=tuple(zip(members[0].row.cloths, per.tolist(), strict=True)),
        )
        out.append(Line(group, tuple(m.row for m in members), group))
    return out


def ordered(lines: list[Line], order: Sequence[str]) -> list[Line]:
    def key(line: Line) -> tuple[int, str, str]:
        r = line.shown
        rank = order.index(r.variant) if r.variant in order else len(order)
        return (rank, r.label, r.run)

    return sorted(lines, key=key)


def _unique_labels(lines: list[Line]) -> list[Line]:
    """Give duplicated labels within one column the run's name (runs and group alike)."""
    seen: dict[tuple[str, str, str], int] = {}
    for line in lines:
        r = line.shown
        k = (r.label, r.env, r.dataset_version)
        seen[k] = seen.get(k, 0) + 1
    out = []
    for line in lines:
        r = line.shown
        if seen[(r.label, r.env, r.dataset_version)] > 1:
            label = f"{r.label} [{r.run}]"

            def named(x: ResultRow, label: str = label) -> ResultRow:
                return replace(x, label=label)

            line = Line(
                named(r),
                tuple(named(x) for x in line.runs),
                None if line.group is None else named(line.group),
            )
        out.append(line)
    return out


def _columns(rows: Sequence[ResultRow]) -> list[tuple[str, str]]:
    cols = sorted({(r.env, r.dataset_version) for r in rows})
    return cols


def column_name(col: tuple[str, str], multi: bool, names: Mapping[str, str]) -> str:
    env, version = col
    return f"{env} ({names.get(version, version)})" if multi else env


def _pivot(
    rows: Sequence[ResultRow], scale: float, unit: str, names: Mapping[str, str]
) -> tuple[str, list[list[str]]]:
    cols = _columns(rows)
    multi = len({c[1] for c in cols}) > 1
    labels = list(dict.fromkeys(r.label for r in rows))
    headers = ["Model"] + [f"{column_name(c, multi, names)} MSE{unit}" for c in cols]
    body = []
    for label in labels:
        cells = [label]
        for c in cols:
            hit = [r for r in rows if r.label == label and (r.env, r.dataset_version) == c]
            cell = mean_std(hit[0].mean, hit[0].std, scale) if hit else "-"
            if hit and hit[0].seeds > 1 and hit[0].seed_std is not None:
                cell += seed_spread(hit[0].seeds, hit[0].seed_std, scale)
            if hit and hit[0].samples_of is not None:
                cell += f" (n = {hit[0].samples} of {hit[0].samples_of})"
            cells.append(cell)
        body.append(cells)
    return markdown_table(headers, body), body


# what names a row in the CSVs: its table, label, model or floor, column and run(s)
_ROW_KEY = ("table", "label", "variant", "env", "dataset_version", "run")

CSV_HEADER = (
    *_ROW_KEY,
    "T",
    "split",
    "samples",
    "mean",
    "std",
    "selection",
    "samples_of",
    "kind",
    "seed",
    "seeds",
    "seed_std",
)


def csv_rows(rows: Sequence[ResultRow]) -> list[list[Any]]:
    return [[getattr(r, k) for k in CSV_HEADER] for r in rows]


# per_cloth.csv: a row's identity (as in results.csv), then one cloth and its MSE
PER_CLOTH_HEADER = (
    *_ROW_KEY,
    "split",
    "kind",
    "seed",
    "seeds",
    "sample_id",
    "mse",
)


def per_cloth_rows(rows: Sequence[ResultRow]) -> list[list[Any]]:
    """One CSV row per row of ``rows`` and cloth it scored, in the rows' order."""
    head = PER_CLOTH_HEADER[:-2]
    return [[*(getattr(r, k) for k in head), c, m] for r in rows for c, m in r.per_cloth]


def b2l_row(run: Run, row: ResultRow) -> ResultRow:
    """Label a run of the Bandage2Lifting table: transferred as is, direct ones as X(L)."""
    var = run.cfg.variant
    label = display_name(var)
    if run.role != "transfer" and var.uses_observations:
        letter = run.env[:1].upper()
        label = f"EDO({letter})-Net" if var is Variant.EDO else f"{label}({letter})"
    return replace(row, table="bandage2lifting", label=label)


def b2l_key(r: ResultRow) -> tuple[int, int, str]:
    """NC first, then the transferred models, then the direct references, OF last."""
    direct = r.label.endswith(")") or r.label.endswith(")-Net")
    group = 0 if r.variant == "NC" else 3 if r.variant == "OF" else 2 if direct else 1
    rank = FORWARD_ORDER.index(r.variant) if r.variant in FORWARD_ORDER else len(FORWARD_ORDER)
    return (group, rank, r.label)


FLOORS_PURPOSE = (
    "The rows marked `floor: …` are references that learn nothing, computed from the training "
    "cloths alone and scored exactly like the models; they show whether an environment can be "
    "solved without the exploratory action (a model that does not beat them has not used what "
    "it observed)."
)


_FORWARD_FLOORS = (
    "floor rows (references, no learning, from the train split): per-level mean = the mean "
    "train δG of the environment at the test datapoint's action level; nearest cloth by G0 / by "
    "parameters = the δG at that level of the training cloth with the nearest initial graph / "
    "nearest physical parameters (those that vary, over their train std); the nearest level "
    "the cloth has where it lacks that one, equally near cloths averaged. Where the graphs were "
    "measured by a simulated sensor, floor: sensor = the simulation mesh's true δG scored "
    "against the measured δG, the error of a model that knew the cloth exactly: how much of "
    "every row's error is the sensor's."
)


_INVERSE_FLOORS = (
    "floor rows (references, no learning, from the train split): train mean action = the mean "
    "normalised train action of the environment; nearest cloth by G0 / by parameters = the "
    "action of that training cloth's datapoint whose δG is nearest to the test datapoint's."
)


_SEEDS_NOTE = (
    "(k seeds: ± s): a row of k runs that differ only by their seed gives the mean over the "
    "seeds ± the std across test cloths of the seed-averaged per-cloth MSE, and s, the std "
    "across seeds of the runs' MSEs (population stds); results.csv has every run as well."
)


@dataclass
class Tables:
    """What the report has written so far, and the reference floors each table needs.

    ``sources`` maps each table column, (env, dataset version), to the export its runs were
    trained on and the environment to load from it; ``names`` the dataset versions to the names
    shown when a table has columns of several exports.
    """

    out_dir: Path
    split: str
    data: Data
    names: Mapping[str, str]
    sources: Mapping[tuple[str, str], tuple[Path, str | None]]
    skipped: dict[str, str]
    tables: dict[str, Path] = field(default_factory=dict)
    csvs: dict[str, Path] = field(default_factory=dict)
    figures: dict[str, Path] = field(default_factory=dict)
    sections: list[str] = field(default_factory=list)
    rows: list[ResultRow] = field(default_factory=list)  # every run's row
    seed_groups: list[ResultRow] = field(default_factory=list)
    references: list[ResultRow] = field(default_factory=list)
    results: list[ResultRow] = field(default_factory=list)  # results.csv, in table order
    _floors: dict[tuple[str, str, bool], list[Floor]] = field(default_factory=dict)

    def floor_rows(
        self, table: str, cols: Sequence[tuple[str, str]], inverse: bool
    ) -> tuple[list[ResultRow], list[str]]:
        """The floors of a table's columns, and a note per floor not computed for a column."""
        rows: list[ResultRow] = []
        notes: list[str] = []
        multi = len({c[1] for c in cols}) > 1
        for env, version in cols:
            ds, cfg_env = self.sources[(env, version)]
            key = (env, version, inverse)
            if key not in self._floors:
                self._floors[key] = score_floors(self.data, ds, cfg_env, self.split, inverse)
            where = column_name((env, version), multi, self.names)
            for f in self._floors[key]:
                p = f.prediction
                if f.scores is None:
                    notes.append(f"{p.label}: not computed for {where}: {p.note}.")
                    self.skipped[f"{p.label} ({table}, {where})"] = str(p.note)
                    continue
                mean, std = spread(f.scores.per)
                rows.append(
                    ResultRow(
                        table=table,
                        label=p.label,
                        variant=p.key,
                        env=env,
                        dataset_version=version,
                        run="",
                        T=None,
                        split=self.split,
                        samples=int(f.scores.per.numel()),
                        mean=mean,
                        std=std,
                        selection="",
                        samples_of=f.scores.samples_of,
                        kind="reference",
                        per_cloth=f.scores.pairs(),
                    )
                )
        return rows, notes

    def emit(
        self,
        name: str,
        title: str,
        table_lines: list[Line],
        scale: float,
        unit: str,
        inverse: bool = False,
    ) -> tuple[str, list[ResultRow], list[ResultRow]]:
        """Write one table (models, then floors); return its Markdown, models and floors."""
        split = self.split
        table_lines = _unique_labels(table_lines)
        shown = [line.shown for line in table_lines]
        floors, floor_notes = self.floor_rows(name, _columns(shown), inverse)
        md, _ = _pivot([*shown, *floors], scale, unit, self.names)
        models_of = any(r.samples_of is not None for r in shown)
        floors_of = any(r.samples_of is not None for r in floors)
        if models_of:
            md += (
                "\n(n = k of N): a model that needs physical properties, scored on the k of the "
                f"N {split} cloths that have them all"
                + ("; a floor by parameters, on those with a known parameter" if floors_of else "")
                + ".\n"
            )
        elif floors_of:
            md += (
                "\n(n = k of N): a floor by parameters, scored on the k of the N "
                f"{split} cloths with a known parameter.\n"
            )
        if any(r.seeds > 1 for r in shown):
            md += "\n" + _SEEDS_NOTE + "\n"
        if floors or floor_notes:
            md += "\n" + (_INVERSE_FLOORS if inverse else _FORWARD_FLOORS) + "\n"
            md += "".join(f"\n- {n}" for n in floor_notes) + ("\n" if floor_notes else "")
        written = [
            x for line in table_lines for x in (*line.runs, *([line.group] if line.group else []))
        ]
        self.tables[name] = write_text(self.out_dir / f"{name}.md", f"## {title}\n\n{md}")
        self.csvs[name] = write_text(
            self.out_dir / f"{name}.csv", csv_bytes(CSV_HEADER, csv_rows([*written, *floors]))
        )
        self.results.extend([*written, *floors])
        self.rows.extend(x for line in table_lines for x in line.runs)
        self.seed_groups.extend(line.group for line in table_lines if line.group is not None)
        self.references.extend(floors)
        self.sections.append(f"## {title}\n\n{md}")
        return md, shown, floors
