"""`edopipe evaluate RUN... --out REPORT_DIR`: the paper's experiments on unseen test samples.

Every given run (a folder written by :func:`edopipe.train.train`) is evaluated on the ``test``
split of the export it was trained on (found through its run card, or among ``dataset_dirs``),
and sorted by its card into the experiments of Section VI:

1. **Generalisation** (Table II): forward runs trained directly on their environment.
   Test MSE of the predicted state, in normalised units: the MSE of the normalised
   displacement δĜ against δG (the state error Ĝ_t - G_t divided by the train std of δG), per
   test sample (mean over its datapoints, nodes and axes), then mean ± std (population std)
   across the test samples, per environment.
2. **Decoding physical properties** (the regression figure): for every forward EDO, EDO1 or OS
   run, f_φ is frozen and an MLP (3 hidden layers of 64, ReLU) is trained, full batch with Adam,
   from z to the normalised ground-truth parameters of the train samples; MSE against T on the
   train (seen) and test (unseen) samples. T observations are taken as in training (evenly
   spaced, ending at the last recorded one); EDO1 only at T = 1. Only the samples that have
   every physical property are probed (the table gives how many); without any, it is skipped.
3. **Bandage2Lifting** (Table I a): forward runs started from another environment's run
   (``init_from``), against the runs trained directly on the target environment: NC, OF and
   EDO as EDO(L)-Net.
4. **Inverse dynamics** (Table I b): runs with ``inverse=True``; MSE of the normalised action.
5. **Qualitative figure**: for two test cloths with the most different parameters, the initial,
   true and predicted graphs (at the largest action) of EDO-Net and NC side by side.

Models that need physical properties (OF, OI, a forward OS, see :mod:`edopipe.groundtruth`)
are scored on the test cloths that have them all; their cells then say ``(n = k of N)``.

**Reference floors.** Every δG table (generalisation, Bandage2Lifting) and the inverse table
also carry rows ``floor: ...``: predictors that learn nothing (:mod:`edopipe.floors`: the
per-level mean of the training δG, the nearest training cloth by G0 and by true parameters; for
inverse models the train mean action and the nearest cloths' actions), computed from the train
split of the export the column's runs were trained on and scored exactly like the models: the
same split, environment, normalised tensors (:meth:`_Data.split` and
:func:`edopipe.train.prepare_data`) and per-cloth averaging (:func:`_cloth_mse`). They tell
whether an environment can be solved without the exploratory action.

**Seeds.** Runs that differ only by their seed (the same config otherwise, role and dataset)
are one table row: the mean over the seeds, ± the std across test cloths of the seed-averaged
per-cloth MSE, then ``(k seeds: ± s)``, the std across seeds of the runs' MSEs (population
stds). A row of one run looks as it always did.

Outputs in ``out_dir``: ``<table>.md`` and ``<table>.csv`` per table, ``results.csv`` (every
number), PNG figures and ``report.md`` linking them all. The CSVs hold one row per run
(``kind`` model, its ``seed``), one per group of seeds (``kind`` model, ``seed`` empty,
``seeds`` k, ``seed_std``, ``run`` the runs joined by ``;``) and one per floor (``kind``
reference, ``variant`` the floor's key, ``run`` empty).
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from edopipe.data import SplitTensors, load_split, model_param_names, statistics
from edopipe.datasets.export import DatasetCard, read_card
from edopipe.datasets.versioning import CARD_NAME
from edopipe.errors import InputError, UsageError
from edopipe.floors import FloorData, FloorPrediction, forward_floors, inverse_floors, varies
from edopipe.groundtruth import (
    complete,
    needs_ground_truth,
    no_cloths_error,
    not_probed,
    restrict,
    used_in_run,
)
from edopipe.model import Variant
from edopipe.report import (
    GraphPanel,
    ProbeRow,
    csv_bytes,
    markdown_table,
    mean_std,
    plot_bars,
    plot_graphs,
    seed_spread,
    write_probe,
    write_text,
)
from edopipe.train import (
    EVAL_CHUNK,
    DeviceData,
    LoadedRun,
    TrainConfig,
    display_name,
    exploration_indices,
    load_run,
    param_statistics,
    prepare_data,
    resolve_device,
)

__all__ = ["DEFAULT_PROBE_T", "EvaluateReport", "ProbeRow", "ResultRow", "evaluate"]

DEFAULT_PROBE_T = (1, 2, 5, 10, 20, 30)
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


@dataclass(frozen=True)
class EvaluateReport:
    """What :func:`evaluate` wrote: table and figure paths, and every number."""

    out_dir: Path
    report: Path
    tables: Mapping[str, Path]  # name -> Markdown
    csv: Mapping[str, Path]  # name -> CSV
    figures: Mapping[str, Path]  # name -> PNG
    generalisation: str  # the Markdown generalisation table (Table II), for printing
    rows: tuple[ResultRow, ...]  # one per run and table it is in
    probe: tuple[ProbeRow, ...]
    skipped: Mapping[str, str] = field(default_factory=dict)  # section -> why it is empty
    seed_groups: tuple[ResultRow, ...] = ()  # one per group of runs that differ by seed only
    references: tuple[ResultRow, ...] = ()  # the floors, per table and column

    def paths(self) -> list[Path]:
        """Every written file."""
        return [self.report, *self.tables.values(), *self.csv.values(), *self.figures.values()]

    def results(self) -> tuple[ResultRow, ...]:
        """Every row of ``results.csv`` (which orders them per table): runs, groups, floors."""
        return (*self.rows, *self.seed_groups, *self.references)


# --------------------------------------------------------------------------------------------
# Runs and their data


@dataclass(frozen=True)
class _Run:
    loaded: LoadedRun
    dataset_dir: Path
    role: str  # generalisation, transfer, inverse

    @property
    def cfg(self) -> TrainConfig:
        return self.loaded.config

    @property
    def env(self) -> str:
        return str(self.cfg.env) if self.cfg.env is not None else "all"


def _find_dataset(run_dir: Path, card: Mapping[str, Any], candidates: Sequence[Path]) -> Path:
    """The export a run was trained on: among ``candidates``, else where its card points."""
    want = card["dataset"]["version_id"]
    tried = []
    for c in candidates:
        c = Path(c)
        if (c / CARD_NAME).is_file():
            got = read_card(c, check=False).version_id
            if got == want:
                return c
            tried.append(f"{c} (version {got})")
        else:
            tried.append(f"{c} (not an export)")
    rel = card["dataset"].get("path")
    if rel:
        p = run_dir / rel
        if (p / CARD_NAME).is_file():
            got = read_card(p, check=False).version_id
            if got == want:
                return p
            tried.append(f"{p} (version {got})")
        else:
            tried.append(f"{p} (missing)")
    raise InputError(
        f"Run {run_dir.name} was trained on dataset version {want}, but that export was not "
        f"found (looked at {', '.join(tried) or 'nothing'}); pass its folder with dataset_dirs "
        "(--dataset)."
    )


def _role(loaded: LoadedRun) -> str:
    cfg = loaded.config
    if cfg.inverse:
        return "inverse"
    init = cfg.init_from
    if init and init.get("env") != cfg.env:
        return "transfer"
    return "generalisation"


class _Data:
    """Split tensors per (export, split, env), loaded once and resident on the device."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self._splits: dict[tuple[str, str, str | None], SplitTensors] = {}
        self._cards: dict[str, DatasetCard] = {}

    def card(self, d: Path) -> DatasetCard:
        key = str(d)
        if key not in self._cards:
            self._cards[key] = read_card(d, check=True)
        return self._cards[key]

    def split(self, d: Path, split: str, env: str | None, gt: bool = False) -> SplitTensors:
        """One split; with ``gt`` only its samples that have every physical property."""
        if gt:
            key = (str(d), split + "\0gt", env)
            if key not in self._splits:
                self._splits[key] = restrict(self.split(d, split, env))
            return self._splits[key]
        key = (str(d), split, env)
        if key not in self._splits:
            card = self.card(d)
            if split not in card.splits:
                raise InputError(
                    f"{d} has no {split!r} split to evaluate on (it has "
                    f"{', '.join(card.splits)}); pass split= one of those."
                )
            self._splits[key] = load_split(d, split, env, self.device, normalised=True)
        return self._splits[key]

    def length(self, d: Path) -> int:
        return int(self.card(d).data["shapes"]["exploration"]["graphs"]["shape"][0])

    def prepared(self, run: _Run, split: str, T: int | None = None) -> DeviceData:
        cfg = run.cfg
        st = self.split(run.dataset_dir, split, cfg.env)
        if st.g0.shape[0] == 0:
            raise InputError(
                f"The {split!r} split of {run.dataset_dir} has no {run.env} datapoints to "
                f"evaluate {run.loaded.name} on."
            )
        if needs_ground_truth(cfg.variant, cfg.inverse):
            full, st = st, self.split(run.dataset_dir, split, cfg.env, gt=True)
            if st.g0.shape[0] == 0:
                raise no_cloths_error(
                    run.dataset_dir,
                    split,
                    len(set(full.sample.tolist())),
                    model_param_names(self.card(run.dataset_dir)),
                    f"run {run.loaded.name} ({display_name(cfg.variant)}) cannot be scored on it",
                    ", or leave the run out",
                )
        t = cfg.T if T is None else T
        idx = (
            exploration_indices(self.length(run.dataset_dir), t) if cfg.uses_observations else None
        )
        pnorm = param_statistics(self.card(run.dataset_dir)) if cfg.variant.uses_params else None
        return prepare_data(st, indices=idx, params_norm=pnorm, device=self.device)


@torch.no_grad()
def _predict(run: _Run, d: DeviceData) -> tuple[Tensor, Tensor]:
    """Predictions and targets of every datapoint (δG, or the action for inverse models)."""
    model = run.loaded.model
    preds = []
    for idx in torch.arange(d.n, device=d.g0.device).split(EVAL_CHUNK):
        s = d.sample.index_select(0, idx)
        kw = {
            "obs_graphs": None if d.obs_graphs is None else d.obs_graphs.index_select(0, s),
            "obs_forces": None if d.obs_forces is None else d.obs_forces.index_select(0, s),
            "params": None if d.params is None else d.params.index_select(0, s),
        }
        g0 = d.g0.index_select(0, idx)
        if run.cfg.inverse:
            preds.append(model(g0, d.gt.index_select(0, idx), **kw).action)
        else:
            preds.append(model(g0, d.action.index_select(0, idx), **kw).delta)
    target = d.action if run.cfg.inverse else d.delta
    return torch.cat(preds), target


def _per_sample(err: Tensor, sample: Tensor) -> Tensor:
    """Mean of ``err`` (N,) within each sample present, (S_present,) in sample order."""
    s = int(sample.max().item()) + 1 if sample.numel() else 0
    sums = torch.zeros(s, dtype=torch.float64, device=err.device).index_add_(
        0, sample, err.double()
    )
    counts = torch.bincount(sample, minlength=s)
    present = counts > 0
    return (sums[present] / counts[present]).cpu()


def _cloth_mse(pred: Tensor, target: Tensor, sample: Tensor) -> Tensor:
    """Per cloth present, in sample order: the MSE over its datapoints, nodes and axes.

    Models and floors are both scored through here.
    """
    err = (pred - target).pow(2).flatten(1).mean(1)
    return _per_sample(err, sample)


def _spread(per: Tensor) -> tuple[float, float]:
    """Mean and population std across cloths (NaN without any)."""
    if not per.numel():
        return math.nan, math.nan
    return float(per.mean()), float(per.std(unbiased=False))


def _score(run: _Run, data: _Data, split: str) -> tuple[Tensor, int | None]:
    """The per-cloth MSEs, and (when restricted to the cloths with properties) all the split's."""
    d = data.prepared(run, split)
    pred, target = _predict(run, d)
    per = _cloth_mse(pred, target, d.sample)
    of = None
    if needs_ground_truth(run.cfg.variant, run.cfg.inverse):
        full = len(set(data.split(run.dataset_dir, split, run.cfg.env).sample.tolist()))
        of = full if full != per.numel() else None
    return per, of


# --------------------------------------------------------------------------------------------
# Reference floors


def _train_split(card: DatasetCard) -> str:
    """The split the floors learn from: ``train`` (the first split, which the statistics use)."""
    return "train" if "train" in card.splits else next(iter(card.splits))


def _floor_data(st: SplitTensors, d: DeviceData, inverse: bool) -> FloorData:
    """A split as the floors read it: the models' own prepared (normalised) tensors."""
    dev = d.g0.device
    return FloorData(
        g0=d.g0,
        delta=d.delta,
        target=d.action if inverse else d.delta,
        sample=d.sample,
        env=st.env.to(dev),
        level=st.level.to(dev),
        params=st.params.to(dev),
    )


@dataclass(frozen=True)
class _Floor:
    """One floor scored on one (export, env, split): per-cloth MSEs, or why it was not."""

    prediction: FloorPrediction
    per: Tensor | None
    samples_of: int | None


def _score_floors(
    data: _Data, dataset_dir: Path, env: str | None, split: str, inverse: bool
) -> list[_Floor]:
    """The floors of one export, environment and split, scored as :func:`_score` scores a run."""
    card = data.card(dataset_dir)
    sts = {name: data.split(dataset_dir, name, env) for name in (_train_split(card), split)}
    train_st, test_st = sts[_train_split(card)], sts[split]
    fd = {
        name: _floor_data(
            st, prepare_data(st, indices=None, params_norm=None, device=data.device), inverse
        )
        for name, st in sts.items()
    }
    train_fd, test_fd = fd[_train_split(card)], fd[split]
    pstats = param_statistics(card)  # the card's train statistics, as OF reads its parameters
    usable = pstats[0].numel() == train_st.params.shape[1]
    fn = inverse_floors if inverse else forward_floors
    preds = fn(
        train_fd,
        test_fd,
        param_stats=pstats if usable else None,
        param_names=model_param_names(card),
    )
    cloths = len(set(test_st.sample.tolist()))
    out = []
    for f in preds:
        if f.pred is None:
            out.append(_Floor(f, None, None))
            continue
        keep = f.scored
        if keep is None:
            per = _cloth_mse(f.pred, test_fd.target, test_fd.sample)
        else:
            rows = torch.nonzero(keep).flatten()
            per = _cloth_mse(
                f.pred.index_select(0, rows),
                test_fd.target.index_select(0, rows),
                test_fd.sample.index_select(0, rows),
            )
        out.append(_Floor(f, per, cloths if per.numel() != cloths else None))
    return out


# --------------------------------------------------------------------------------------------
# Seeds


@dataclass(frozen=True)
class _Scored:
    """A run's row in one table, with its per-cloth MSEs."""

    run: _Run
    row: ResultRow
    per: Tensor


@dataclass(frozen=True)
class _Line:
    """One table row: what is shown, and what the CSVs get for it (runs, then their group)."""

    shown: ResultRow
    runs: tuple[ResultRow, ...]
    group: ResultRow | None = None


def _seed_key(e: _Scored) -> str:
    """What runs that differ only by their seed share: the config but the seed (and the names
    of the runs they start from), the table's label, the role and the dataset."""
    cfg = dict(e.run.cfg.to_dict())
    cfg.pop("seed", None)
    init = cfg.get("init_from")
    if init:
        cfg["init_from"] = {k: init.get(k) for k in ("variant", "env", "dataset_version")}
    key = [e.row.table, e.row.label, e.row.env, e.run.role, e.row.dataset_version, cfg]
    return json.dumps(key, sort_keys=True, default=str)


def _lines(entries: Sequence[_Scored]) -> list[_Line]:
    """Table rows of scored runs: runs that differ only by their (distinct) seeds are one row."""
    groups: dict[str, list[_Scored]] = {}
    for e in entries:
        groups.setdefault(_seed_key(e), []).append(e)
    out: list[_Line] = []
    for members in groups.values():
        members = sorted(members, key=lambda e: (e.run.cfg.seed, e.row.run))
        seeds = [m.run.cfg.seed for m in members]
        same_cloths = len({m.per.numel() for m in members}) == 1
        if len(members) == 1 or len(set(seeds)) != len(seeds) or not same_cloths:
            out.extend(_Line(m.row, (m.row,)) for m in members)
            continue
        per = torch.stack([m.per for m in members]).mean(0)
        mean, std = _spread(per)
        means = torch.tensor([m.row.mean for m in members], dtype=torch.float64)
        group = replace(
            members[0].row,
            run=";".join(m.row.run for m in members),
            mean=mean,
            std=std,
            seed=None,
            seeds=len(members),
            seed_std=float(means.std(unbiased=False)),
        )
        out.append(_Line(group, tuple(m.row for m in members), group))
    return out


# --------------------------------------------------------------------------------------------
# Labels and tables


def _ordered(lines: list[_Line], order: Sequence[str]) -> list[_Line]:
    def key(line: _Line) -> tuple[int, str, str]:
        r = line.shown
        rank = order.index(r.variant) if r.variant in order else len(order)
        return (rank, r.label, r.run)

    return sorted(lines, key=key)


def _unique_labels(lines: list[_Line]) -> list[_Line]:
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

            line = _Line(
                named(r),
                tuple(named(x) for x in line.runs),
                None if line.group is None else named(line.group),
            )
        out.append(line)
    return out


def _columns(rows: Sequence[ResultRow]) -> list[tuple[str, str]]:
    cols = sorted({(r.env, r.dataset_version) for r in rows})
    return cols


def _column_name(col: tuple[str, str], multi: bool, names: Mapping[str, str]) -> str:
    env, version = col
    return f"{env} ({names.get(version, version)})" if multi else env


def _pivot(
    rows: Sequence[ResultRow], scale: float, unit: str, names: Mapping[str, str]
) -> tuple[str, list[list[str]]]:
    cols = _columns(rows)
    multi = len({c[1] for c in cols}) > 1
    labels = list(dict.fromkeys(r.label for r in rows))
    headers = ["Model"] + [f"{_column_name(c, multi, names)} MSE{unit}" for c in cols]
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


_CSV_HEADER = (
    "table",
    "label",
    "variant",
    "env",
    "dataset_version",
    "run",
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


def _csv_rows(rows: Sequence[ResultRow]) -> list[list[Any]]:
    return [[getattr(r, k) for k in _CSV_HEADER] for r in rows]


def _b2l_row(run: _Run, row: ResultRow) -> ResultRow:
    """Label a run of the Bandage2Lifting table: transferred as is, direct ones as X(L)."""
    var = run.cfg.variant
    label = display_name(var)
    if run.role != "transfer" and var.uses_observations:
        letter = run.env[:1].upper()
        label = f"EDO({letter})-Net" if var is Variant.EDO else f"{label}({letter})"
    return replace(row, table="bandage2lifting", label=label)


def _b2l_key(r: ResultRow) -> tuple[int, int, str]:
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
    "the cloth has where it lacks that one, equally near cloths averaged."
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


# --------------------------------------------------------------------------------------------
# The probe


def _probe_mlp(p: int, out: int) -> nn.Module:
    return nn.Sequential(
        nn.Linear(p, 64),
        nn.ReLU(),
        nn.Linear(64, 64),
        nn.ReLU(),
        nn.Linear(64, 64),
        nn.ReLU(),
        nn.Linear(64, out),
    )


@torch.no_grad()
def _z(run: _Run, d: DeviceData) -> Tensor:
    adaptation = getattr(run.loaded.model, "adaptation", None)
    assert adaptation is not None and d.obs_graphs is not None and d.obs_forces is not None
    return adaptation(d.obs_graphs, d.obs_forces)  # type: ignore[no-any-return]


def _fit_probe(z_train: Tensor, y_train: Tensor, epochs: int, seed: int) -> nn.Module:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        mlp = _probe_mlp(z_train.shape[1], y_train.shape[1])
    mlp.to(z_train.device)
    opt = torch.optim.Adam(mlp.parameters(), lr=1e-3)
    for _ in range(epochs):
        opt.zero_grad(set_to_none=True)
        loss = torch.nn.functional.mse_loss(mlp(z_train), y_train)
        loss.backward()
        opt.step()
    return mlp.eval()


def _probe_run(
    run: _Run, data: _Data, split: str, T_values: Sequence[int], epochs: int, seed: int
) -> list[ProbeRow]:
    card = data.card(run.dataset_dir)
    mean, std = param_statistics(card)
    mean, std = mean.to(data.device), std.to(data.device)
    length = data.length(run.dataset_dir)
    rows = []
    Ts = [1] if run.cfg.variant is Variant.EDO1 else [t for t in T_values if 1 <= t <= length]
    # Only the cloths with every physical property are fitted and scored.
    keep = {n: _complete(data, run, n) for n in ("train", split)}
    for T in Ts:
        idx = exploration_indices(length, T)
        zs = {}
        ys = {}
        for name in ("train", split):
            st = data.split(run.dataset_dir, name, run.cfg.env)
            d = prepare_data(st, indices=idx, params_norm=None, device=data.device)
            rows_ = torch.nonzero(keep[name]).flatten()
            zs[name] = _z(run, d).index_select(0, rows_)
            y = st.params.to(data.device, torch.float32).index_select(0, rows_)
            ys[name] = (y - mean) / std
        mlp = _fit_probe(zs["train"], ys["train"], epochs, seed)
        with torch.no_grad():
            seen = torch.nn.functional.mse_loss(mlp(zs["train"]), ys["train"])
            unseen = torch.nn.functional.mse_loss(mlp(zs[split]), ys[split])
        rows.append(
            ProbeRow(
                label=display_name(run.cfg.variant),
                variant=run.cfg.variant.value,
                env=run.env,
                run=run.loaded.name,
                T=T,
                train_T=run.cfg.T,
                seen=float(seen),
                unseen=float(unseen),
                seen_n=(int(keep["train"].sum()), keep["train"].numel()),
                unseen_n=(int(keep[split].sum()), keep[split].numel()),
            )
        )
    return rows


def _complete(data: _Data, run: _Run, split: str) -> Tensor:
    return complete(data.split(run.dataset_dir, split, run.cfg.env).params)


# --------------------------------------------------------------------------------------------
# The qualitative figure


def _pick_samples(params: Tensor, present: list[int]) -> list[int]:
    """Two samples with the most different (normalised) parameters, or the first and last.

    Only samples with every property are compared, when at least two have them all.
    """
    if len(present) <= 2:
        return present
    known = [s for s in present if params.shape[1] and bool(torch.isfinite(params[s]).all())]
    if len(known) >= 2:
        present = known
    p = params[present]
    if p.numel() and not bool(torch.isnan(p).any()):
        std = p.std(0, unbiased=False)
        q = (p - p.mean(0)) / torch.where(std > 0, std, torch.ones_like(std))
        best = max(
            itertools.combinations(range(len(present)), 2),
            key=lambda ij: float((q[ij[0]] - q[ij[1]]).pow(2).sum()),
        )
        return [present[best[0]], present[best[1]]]
    return [present[0], present[-1]]


def _qualitative(
    env_runs: Sequence[_Run], data: _Data, split: str, out: Path, names: Sequence[str]
) -> Path | None:
    edo = next((r for r in env_runs if r.cfg.variant is Variant.EDO), None)
    nc = next((r for r in env_runs if r.cfg.variant is Variant.NC), None)
    runs = [r for r in (edo, nc) if r is not None]
    if not runs:
        return None
    first = runs[0]
    st = data.split(first.dataset_dir, split, first.cfg.env)
    stats = statistics(first.dataset_dir)
    pm, ps = (t.to(data.device) for t in stats[f"positions/{first.cfg.env}"])
    dm, ds = (t.to(data.device) for t in stats[f"delta/{first.cfg.env}"])
    present = sorted(set(st.sample.tolist()))
    chosen = _pick_samples(st.params.cpu(), present)
    preds = {id(r): _predict(r, data.prepared(r, split))[0] for r in runs}
    card = data.card(first.dataset_dir)
    rows, cols = int(card.graph["rows"]), int(card.graph["cols"])
    figure_rows = []
    for s in chosen:
        rows_of_s = torch.nonzero(st.sample == s).flatten()
        i = int(rows_of_s[torch.argmax(st.level.index_select(0, rows_of_s))])
        g0 = (st.g0[i] * ps + pm).cpu().numpy()
        gt = (st.gt[i] * ps + pm).cpu().numpy()
        panels = [
            GraphPanel("G0 (initial)", g0, rows, cols),
            GraphPanel("Gt (true)", gt, rows, cols),
        ]
        for r in runs:
            delta = (preds[id(r)][i] * ds + dm).cpu().numpy()
            panels.append(
                GraphPanel(f"{display_name(r.cfg.variant)}", g0 + delta, rows, cols, reference=gt)
            )
        # Name only the parameters that vary across the split (mass, size... are constant).
        allp = st.params.cpu()
        vary = [j for j in range(allp.shape[1]) if varies(allp[:, j])]
        p = [float(st.params[s, j]) for j in vary]
        known = all(math.isfinite(v) for v in p)
        shown = [names[j] for j in vary if j < len(names)]
        desc = ", ".join(f"{n} {v:.3g}" for n, v in zip(shown, p, strict=False)) if known else ""
        figure_rows.append((f"{st.sample_ids[s]}" + (f" ({desc})" if desc else ""), panels))
    title = f"{first.env}: initial, true and predicted graphs on test cloths (grey: truth)"
    return plot_graphs(figure_rows, out, title=title)


# --------------------------------------------------------------------------------------------
# evaluate()


def evaluate(
    runs: Sequence[Path],
    out_dir: Path,
    *,
    probe_epochs: int = 1000,
    seed: int = 0,
    split: str = "test",
    probe_T: Sequence[int] | None = None,
    dataset_dirs: Sequence[Path] = (),
    device: str | torch.device = "auto",
    not_trained: Sequence[Mapping[str, Any]] = (),
) -> EvaluateReport:
    """Evaluate finished runs on unseen samples; write Markdown/CSV tables and PNG figures.

    ``not_trained`` lists runs a pipeline's train stage skipped (``name``, ``label`` and
    ``reason``, see :func:`edopipe.groundtruth.write_not_trained`); the report names them.
    """
    if not runs:
        raise UsageError("Give at least one training run folder to evaluate.")
    if not isinstance(probe_epochs, int) or probe_epochs < 1:
        raise UsageError(f"probe_epochs must be a positive integer, not {probe_epochs!r}.")
    out_dir = Path(out_dir)
    dev = resolve_device(device)
    data = _Data(dev)
    loaded_runs: list[_Run] = []
    for r in runs:
        lr = load_run(Path(r), device=dev)
        ds = _find_dataset(Path(r), lr.card, dataset_dirs)
        loaded_runs.append(_Run(lr, ds, _role(lr)))
        data.split(ds, split, lr.config.env)  # a missing split is refused before any work
    out_dir.mkdir(parents=True, exist_ok=True)
    names = {
        r.loaded.dataset_version: str(r.loaded.card["dataset"].get("name") or "")
        or r.loaded.dataset_version
        for r in loaded_runs
    }

    # Scores of every run.
    scored: list[_Scored] = []
    for run in loaded_runs:
        per, of = _score(run, data, split)
        mean, std = _spread(per)
        cfg = run.cfg
        label = display_name(cfg.variant)
        row = ResultRow(
            table="inverse" if run.role == "inverse" else "generalisation",
            label=label,
            variant=cfg.variant.value,
            env=run.env,
            dataset_version=run.loaded.dataset_version,
            run=run.loaded.name,
            T=cfg.T,
            split=split,
            samples=int(per.numel()),
            mean=mean,
            std=std,
            selection=str(run.loaded.card["selection"]["split"]),
            samples_of=of,
            seed=cfg.seed,
        )
        scored.append(_Scored(run, row, per))

    tables: dict[str, Path] = {}
    csvs: dict[str, Path] = {}
    figures: dict[str, Path] = {}
    skipped: dict[str, str] = {
        f"run {r.get('name')} ({r.get('label')})": str(r.get("reason")) for r in not_trained
    }
    sections: list[str] = []
    all_rows: list[ResultRow] = []
    seed_groups: list[ResultRow] = []
    references: list[ResultRow] = []
    results: list[ResultRow] = []  # results.csv: per table, its runs, groups of seeds, floors

    # Where each table column's data lives: (env, version) -> (export, the env to load).
    sources: dict[tuple[str, str], tuple[Path, str | None]] = {
        (r.env, r.loaded.dataset_version): (r.dataset_dir, r.cfg.env) for r in loaded_runs
    }
    floor_cache: dict[tuple[str, str, bool], list[_Floor]] = {}

    def floor_rows(
        table: str, cols: Sequence[tuple[str, str]], inverse: bool
    ) -> tuple[list[ResultRow], list[str]]:
        """The floors of a table's columns, and a note per floor not computed for a column."""
        rows: list[ResultRow] = []
        notes: list[str] = []
        for env, version in cols:
            ds, cfg_env = sources[(env, version)]
            key = (env, version, inverse)
            if key not in floor_cache:
                floor_cache[key] = _score_floors(data, ds, cfg_env, split, inverse)
            multi = len({c[1] for c in cols}) > 1
            where = _column_name((env, version), multi, names)
            for f in floor_cache[key]:
                p = f.prediction
                if f.per is None:
                    notes.append(f"{p.label}: not computed for {where}: {p.note}.")
                    skipped[f"{p.label} ({table}, {where})"] = str(p.note)
                    continue
                mean, std = _spread(f.per)
                rows.append(
                    ResultRow(
                        table=table,
                        label=p.label,
                        variant=p.key,
                        env=env,
                        dataset_version=version,
                        run="",
                        T=None,
                        split=split,
                        samples=int(f.per.numel()),
                        mean=mean,
                        std=std,
                        selection="",
                        samples_of=f.samples_of,
                        kind="reference",
                    )
                )
        return rows, notes

    def emit(
        name: str, title: str, lines: list[_Line], scale: float, unit: str, inverse: bool = False
    ) -> tuple[str, list[ResultRow], list[ResultRow]]:
        """Write one table (models, then floors); return its Markdown, models and floors."""
        lines = _unique_labels(lines)
        shown = [line.shown for line in lines]
        floors, floor_notes = floor_rows(name, _columns(shown), inverse)
        md, _ = _pivot([*shown, *floors], scale, unit, names)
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
        written = [x for line in lines for x in (*line.runs, *([line.group] if line.group else []))]
        tables[name] = write_text(out_dir / f"{name}.md", f"## {title}\n\n{md}")
        csvs[name] = write_text(
            out_dir / f"{name}.csv", csv_bytes(_CSV_HEADER, _csv_rows([*written, *floors]))
        )
        results.extend([*written, *floors])
        all_rows.extend(x for line in lines for x in line.runs)
        seed_groups.extend(line.group for line in lines if line.group is not None)
        references.extend(floors)
        sections.append(f"## {title}\n\n{md}")
        return md, shown, floors

    # 1. Generalisation (Table II).
    gen = _ordered(_lines([e for e in scored if e.run.role == "generalisation"]), FORWARD_ORDER)
    generalisation_md = ""
    if gen:
        generalisation_md, shown, floors = emit(
            "generalisation",
            f"Generalisation to unseen cloths (Table II): {split} MSE of the predicted state, "
            "normalised units, mean ± std across samples",
            gen,
            FORWARD_SCALE,
            " (×10⁻³)",
        )
        multi = len({r.dataset_version for r in shown}) > 1

        def panel(r: ResultRow) -> str:
            return _column_name((r.env, r.dataset_version), multi, names)

        panels = list(dict.fromkeys(panel(r) for r in shown))
        figures["generalisation"] = plot_bars(
            {p: [(r.label, r.mean, r.std) for r in shown if panel(r) == p] for p in panels},
            out_dir / "generalisation.png",
            ylabel=f"{split} MSE (normalised)",
            title="Generalisation to unseen cloths"
            + (" (lines: reference floors)" if floors else ""),
            references={p: [(r.label, r.mean) for r in floors if panel(r) == p] for p in panels},
        )
    else:
        skipped["generalisation"] = "no forward run trained directly on its environment"

    # 2. Decoding physical properties (the regression figure).
    probe_rows: list[ProbeRow] = []
    T_values = sorted(set(probe_T if probe_T is not None else DEFAULT_PROBE_T))
    probe_runs = [
        r for r in loaded_runs if r.role == "generalisation" and r.cfg.variant.uses_observations
    ]
    why_not = {
        r.loaded.name: not_probed(
            data.card(r.dataset_dir),
            {n: data.split(r.dataset_dir, n, r.cfg.env).params for n in ("train", split)},
        )
        for r in probe_runs
    }
    for pr in probe_runs:
        if why_not[pr.loaded.name] is None:
            Ts = sorted(set(T_values) | {pr.cfg.T})
            probe_rows.extend(_probe_run(pr, data, split, Ts, probe_epochs, seed))
    if probe_rows:
        section, tables["probe"], csvs["probe"], figures["probe"] = write_probe(probe_rows, out_dir)
        sections.append(section)
    elif not probe_runs:
        skipped["probe"] = "no forward EDO, EDO1 or OS run"
    else:
        skipped["probe"] = "; ".join(sorted({str(v) for v in why_not.values()}))
    left_out = {k: v for k, v in why_not.items() if v is not None}
    if left_out and probe_rows:
        skipped["probe (some runs)"] = "; ".join(f"{k}: {v}" for k, v in left_out.items())

    # 3. Bandage2Lifting (Table I a).
    transfer = [e.run for e in scored if e.run.role == "transfer"]
    if transfer:
        targets = {(run.env, run.loaded.dataset_version) for run in transfer}
        b2l = [
            _Scored(e.run, _b2l_row(e.run, e.row), e.per)
            for e in scored
            if e.run.role != "inverse" and (e.run.env, e.row.dataset_version) in targets
        ]
        emit(
            "bandage2lifting",
            "Bandage2Lifting (Table I a): f_φ pretrained on another environment and frozen, "
            f"g fine-tuned; {split} MSE of δG, normalised units (X(L): trained on the target "
            "environment directly)",
            sorted(_lines(b2l), key=lambda line: _b2l_key(line.shown)),
            FORWARD_SCALE,
            " (×10⁻³)",
        )
    else:
        skipped["bandage2lifting"] = (
            "no run trained with init_from on another environment (train(..., init_from=RUN, "
            "freeze_adaptation=True, env='lift'))"
        )

    # 4. Inverse dynamics (Table I b).
    inv = _ordered(_lines([e for e in scored if e.run.role == "inverse"]), INVERSE_ORDER)
    if inv:
        emit(
            "inverse",
            f"Inverse dynamics (Table I b): {split} MSE of the normalised action",
            inv,
            1.0,
            "",
            inverse=True,
        )
    else:
        skipped["inverse"] = "no run trained with inverse=True"

    # 5. Qualitative figure per environment.
    gen_runs = [r for r in loaded_runs if r.role == "generalisation"]
    for env, version in sorted({(r.env, r.loaded.dataset_version) for r in gen_runs}):
        env_runs = [r for r in gen_runs if r.env == env and r.loaded.dataset_version == version]
        multi = len({r.loaded.dataset_version for r in gen_runs}) > 1
        key = f"qualitative_{env}" + (f"_{version}" if multi else "")
        pn = list(model_param_names(data.card(env_runs[0].dataset_dir)))
        path = _qualitative(env_runs, data, split, out_dir / f"{key}.png", pn)
        if path is not None:
            figures[key] = path
    if not any(k.startswith("qualitative") for k in figures):
        skipped["qualitative"] = "no EDO-Net or NC forward run"

    # Everything, and the index.
    csvs["results"] = write_text(
        out_dir / "results.csv", csv_bytes(_CSV_HEADER, _csv_rows(results))
    )
    runs_md = markdown_table(
        [
            "run",
            "model",
            "env",
            "T",
            "seed",
            "role",
            "dataset",
            "best epoch",
            "selection",
            "cloths",
        ],
        [
            [
                r.loaded.name,
                display_name(r.cfg.variant) + (" (inverse)" if r.cfg.inverse else ""),
                r.env,
                str(r.cfg.T),
                str(r.cfg.seed),
                r.role,
                r.loaded.dataset_version,
                str(r.loaded.card["metrics"]["best_epoch"]),
                str(r.loaded.card["selection"]["split"]),
                used_in_run(r.loaded.card),
            ]
            for r in loaded_runs
        ],
    )
    fig_md = "\n".join(f"![{k}]({p.name})" for k, p in figures.items())
    skip_md = "\n".join(f"- {k}: {v}" for k, v in skipped.items())
    text = "# EDO-Net evaluation\n\n## Runs\n\n" + runs_md + "\n"
    if references:
        text += FLOORS_PURPOSE + "\n\n"
    text += "\n".join(sections)
    if fig_md:
        text += "\n## Figures\n\n" + fig_md + "\n"
    if skip_md:
        text += "\n## Not evaluated\n\n" + skip_md + "\n"
    report = write_text(out_dir / "report.md", text)
    return EvaluateReport(
        out_dir=out_dir,
        report=report,
        tables=tables,
        csv=csvs,
        figures=figures,
        generalisation=generalisation_md,
        rows=tuple(all_rows),
        probe=tuple(probe_rows),
        skipped=skipped,
        seed_groups=tuple(seed_groups),
        references=tuple(references),
    )
