"""Reference floors: predictors that learn nothing, scored by `edopipe evaluate` next to the models.

Each floor predicts the test datapoints of one environment from the training split alone, in the
normalised units the models are scored in (the caller hands both splits over as the models see
them, so the floors follow whatever normalisation the models' MSE uses). They tell whether an
environment can be solved without the exploratory action: a model that does not beat them has
not used what it observed.

Forward floors (the target is δG):

* **per-level mean** (NC's floor): the mean δG of the training datapoints of the same
  environment at the same action level (``level``).
* **nearest cloth by G0**: the δG, at the same level, of the training cloth whose initial graph
  G0 (same environment) is nearest, Euclidean over every node and axis of the normalised G0.
* **nearest cloth by parameters**: the same with the cloth whose physical parameters are
  nearest, over the parameters that vary on the training split, each divided by its train std
  (the card's statistics). Only training cloths with every such parameter are candidates; a
  test cloth is compared over the parameters it has, and one with none of them is not scored.
  Without any varying parameter the floor is skipped, with a note.

Inverse floors (the target is the action):

* **train mean action**: the mean action of the environment's training datapoints.
* **nearest cloth by G0** / **by parameters**: the action of the nearest cloth's training
  datapoint whose δG is nearest (Euclidean over the normalised δG) to the test datapoint's.

Details that every floor shares: a cloth is one sample in one environment; where the chosen
training cloth (for the per-level mean: the whole environment) has no datapoint at the wanted
level, the nearest level it has is used (the lower one on a tie), and several datapoints at one
level are averaged. Where several training cloths are equally near (within a relative 1e-6, as
when every cloth starts from the same flat grid), their predictions are averaged.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = [
    "FLOOR_PREFIX",
    "FloorData",
    "FloorPrediction",
    "forward_floors",
    "inverse_floors",
    "varies",
]

FLOOR_PREFIX = "floor: "
TIE_RTOL = 1e-6  # training cloths this close (relative) to the nearest one count as equally near


class FloorData(NamedTuple):
    """One split's datapoints as the floors read them (normalised, as the models see them)."""

    g0: Tensor  # (N, V, 3) initial graphs
    delta: Tensor  # (N, V, 3) δG
    target: Tensor  # (N, ...) what is predicted: δG, or the (N, 1) action
    sample: Tensor  # (N,) index into ``params``
    env: Tensor  # (N,) environment codes
    level: Tensor  # (N,) action levels
    params: Tensor  # (S, P) physical parameters as recorded (NaN where missing)
    delta_mesh: Tensor | None = None  # (N, V, 3) the simulation mesh's δG beside a measured one


SENSOR_FLOOR = "sensor: the mesh's true δG"
"""The sensor floor's name: the simulation mesh's δG scored against the measured δG, i.e. the
error of a model that predicted the cloth exactly, seen through the sensors."""


@dataclass(frozen=True)
class FloorPrediction:
    """One floor's predictions of the test datapoints, or why it was not computed."""

    key: str  # per-level-mean, nearest-g0, nearest-params or mean-action
    name: str  # what the tables call it, after FLOOR_PREFIX
    pred: Tensor | None  # (N, ...) like the test target; None when skipped
    scored: Tensor | None = None  # (N,) bool: the rows it predicts; None: every row
    note: str | None = None  # why it was skipped

    @property
    def label(self) -> str:
        """The tables' row label, e.g. ``floor: per-level mean``."""
        return FLOOR_PREFIX + self.name


def varies(column: Tensor) -> bool:
    """Whether the known (finite) values of a parameter differ."""
    known = column[torch.isfinite(column)]
    return known.numel() > 1 and float(known.double().std(correction=0)) > 0


# --------------------------------------------------------------------------------------------
# Building blocks


class _Cloths(NamedTuple):
    """The cloths of one environment's rows: their sample indices, and each row's cloth."""

    ids: Tensor  # (C,) sample indices, ascending
    of_row: Tensor  # (n,) position in ``ids`` of each row's cloth


def _cloths(sample: Tensor) -> _Cloths:
    ids, of_row = torch.unique(sample, sorted=True, return_inverse=True)
    return _Cloths(ids, of_row)


def _group_mean(x: Tensor, group: Tensor, n: int) -> Tensor:
    """(n, ...) float64 means of the rows of ``x`` per group (0 where a group is empty)."""
    flat = x.reshape(x.shape[0], -1).double()
    sums = torch.zeros((n, flat.shape[1]), dtype=torch.float64, device=x.device)
    sums.index_add_(0, group, flat)
    counts = torch.bincount(group, minlength=n).clamp(min=1).unsqueeze(1)
    return (sums / counts).reshape(n, *x.shape[1:])


def _level_table(
    target: Tensor, group: Tensor, level: Tensor, groups: int, values: Tensor
) -> tuple[Tensor, Tensor]:
    """Per (group, level) the mean target, and per group and wanted level the nearest level the
    group has (the lower one on a tie): ``(table (G, L, ...), nearest (G, L))``.

    ``level`` indexes ``values`` (L,), the ascending distinct levels, which set the distances.
    """
    n = values.shape[0]
    cell = group * n + level
    table = _group_mean(target, cell, groups * n).reshape(groups, n, *target.shape[1:])
    has = torch.bincount(cell, minlength=groups * n).reshape(groups, n) > 0
    v = values.double()
    gap = (v[:, None] - v[None, :]).abs().expand(groups, n, n)  # (group, wanted, had)
    gap = torch.where(has.unsqueeze(1), gap, torch.full_like(gap, torch.inf))
    return table, gap.argmin(-1)  # argmin returns the first, i.e. lowest, level on a tie


def _ties(dist: Tensor) -> Tensor:
    """(A, B) bool: per row, the columns within TIE_RTOL of its nearest one (finite only)."""
    best = dist.min(1, keepdim=True).values
    return (dist <= best * (1 + TIE_RTOL) + 1e-12) & torch.isfinite(dist)


def _cloth_g0(x: FloorData, rows: Tensor, c: _Cloths) -> Tensor:
    """(C, V*3) each cloth's G0 (the mean over its rows: the export gives one G0 per episode)."""
    return _group_mean(x.g0.index_select(0, rows).flatten(1), c.of_row, len(c.ids))


def _param_columns(
    train: FloorData, tr_ids: Tensor, names: Sequence[str]
) -> tuple[list[int], str | None]:
    """The parameter columns that vary over the training cloths, or why there are none."""
    if train.params.shape[1] == 0:
        return [], "the export records no physical parameters"
    p = train.params.index_select(0, tr_ids)
    cols = [j for j in range(p.shape[1]) if varies(p[:, j])]
    if not cols:
        shown = ", ".join(names) if names else f"{p.shape[1]} parameter(s)"
        return [], f"no physical parameter ({shown}) varies over the training cloths"
    return cols, None


def _param_distances(
    train: FloorData,
    test: FloorData,
    tr: _Cloths,
    te: _Cloths,
    columns: Sequence[int],
    stats: tuple[Tensor, Tensor],
) -> Tensor:
    """(C_test, C_train) distances over the normalised parameters; inf where not comparable.

    Candidates are the training cloths with every parameter of ``columns``; a test cloth is
    compared over those it has (inf everywhere when it has none).
    """
    dev = train.params.device
    cols = torch.tensor(list(columns), dtype=torch.long, device=dev)
    mean, std = (t.to(dev, torch.float64).index_select(0, cols) for t in stats)

    def norm(p: Tensor) -> Tensor:
        return (p.index_select(1, cols).double() - mean) / std

    p_tr = norm(train.params.index_select(0, tr.ids))  # (K, P')
    p_te = norm(test.params.index_select(0, te.ids))  # (C, P')
    known = torch.isfinite(p_te)
    diff = p_te.unsqueeze(1) - p_tr.unsqueeze(0)  # (C, K, P')
    diff = torch.where(known.unsqueeze(1), diff, torch.zeros_like(diff))
    dist = diff.pow(2).sum(-1).sqrt()
    dist = torch.where(torch.isfinite(p_tr).all(1).unsqueeze(0), dist, torch.inf)
    return torch.where(known.any(1, keepdim=True), dist, torch.inf)


class _Builder:
    """One floor's predictions, filled in environment by environment."""

    def __init__(self, key: str, name: str, test: FloorData) -> None:
        self.key, self.name, self.dtype = key, name, test.target.dtype
        self.pred = torch.zeros_like(test.target, dtype=torch.float64)
        self.scored = torch.zeros(test.target.shape[0], dtype=torch.bool, device=test.target.device)

    def put(self, rows: Tensor, values: Tensor) -> None:
        self.pred[rows] = values.double()
        self.scored[rows] = True

    def done(self, note: str | None = None) -> FloorPrediction:
        """The predictions; skipped (``pred=None``, ``note``) when no row could be predicted."""
        if not bool(self.scored.any()):
            return FloorPrediction(self.key, self.name, None, note=note or "nothing to compare")
        every = bool(self.scored.all())
        return FloorPrediction(
            self.key, self.name, self.pred.to(self.dtype), None if every else self.scored
        )


_Value = Callable[[int, Tensor], Tensor]  # (training cloth, test rows) -> predictions


def _over_ties(
    ties: Tensor, of_row: Tensor, value_of: _Value, shape: Sequence[int]
) -> tuple[Tensor, Tensor]:
    """Per test row the mean, over the training cloths tied nearest to its cloth, of
    ``value_of(cloth, rows)``: ``(values (n, ...), scored (n,))``, unscored without any."""
    n = of_row.shape[0]
    total = torch.zeros((n, *shape), dtype=torch.float64, device=of_row.device)
    count = torch.zeros(n, dtype=torch.float64, device=of_row.device)
    for k in torch.nonzero(ties.any(0)).flatten().tolist():
        rows = torch.nonzero(ties[of_row, k]).flatten()
        total[rows] += value_of(k, rows).double()
        count[rows] += 1
    return total / count.clamp(min=1).reshape(n, *([1] * len(shape))), count > 0


# --------------------------------------------------------------------------------------------
# The floors


def _floors(
    train: FloorData,
    test: FloorData,
    param_stats: tuple[Tensor, Tensor] | None,
    param_names: Sequence[str],
    *,
    inverse: bool,
) -> list[FloorPrediction]:
    shape = tuple(test.target.shape[1:])
    suffix = " (action at the nearest δG)" if inverse else ""
    first = (
        _Builder("mean-action", "train mean action", test)
        if inverse
        else _Builder("per-level-mean", "per-level mean", test)
    )
    by_g0 = _Builder("nearest-g0", "nearest cloth by G0" + suffix, test)
    by_params = _Builder("nearest-params", "nearest cloth by parameters" + suffix, test)
    why_not: list[str] = []
    for code in torch.unique(test.env).tolist():
        tr_rows = torch.nonzero(train.env == code).flatten()
        te_rows = torch.nonzero(test.env == code).flatten()
        if tr_rows.numel() == 0:
            why_not.append("no training datapoints of the environment")
            continue  # its test rows stay unscored
        t_target = train.target.index_select(0, tr_rows)
        t_level, e_level = train.level.index_select(0, tr_rows), test.level.index_select(0, te_rows)
        levels = torch.unique(torch.cat([t_level, e_level]))  # ascending
        t_level, e_level = (torch.searchsorted(levels, x) for x in (t_level, e_level))
        tr_c, te_c = (
            _cloths(train.sample.index_select(0, tr_rows)),
            _cloths(test.sample.index_select(0, te_rows)),
        )
        value_of: _Value
        if inverse:
            avg = t_target.double().mean(0, keepdim=True)
            first.put(te_rows, avg.expand(te_rows.numel(), *shape))
            t_delta = train.delta.index_select(0, tr_rows).flatten(1).double()
            e_delta = test.delta.index_select(0, te_rows).flatten(1).double()
            members = [torch.nonzero(tr_c.of_row == k).flatten() for k in range(len(tr_c.ids))]

            def value_of(k: int, rows: Tensor) -> Tensor:
                mine = members[k]  # noqa: B023  (used within this iteration only)
                d = torch.cdist(e_delta.index_select(0, rows), t_delta.index_select(0, mine))  # noqa: B023
                return t_target.index_select(0, mine.index_select(0, d.argmin(1)))  # noqa: B023

        else:
            zero = torch.zeros_like(t_level)
            table, nearest = _level_table(t_target, zero, t_level, 1, levels)
            first.put(te_rows, table[0, nearest[0, e_level]])
            ctable, cnear = _level_table(t_target, tr_c.of_row, t_level, len(tr_c.ids), levels)

            def value_of(k: int, rows: Tensor) -> Tensor:
                return ctable[k, cnear[k, e_level.index_select(0, rows)]]  # noqa: B023

        dists = [
            (by_g0, torch.cdist(_cloth_g0(test, te_rows, te_c), _cloth_g0(train, tr_rows, tr_c)))
        ]
        cols, why = _param_columns(train, tr_c.ids, param_names)
        if why is None and param_stats is None:
            why = "no train statistics of the physical parameters"
        if why is None and param_stats is not None:
            dists.append((by_params, _param_distances(train, test, tr_c, te_c, cols, param_stats)))
        elif why is not None:
            why_not.append(why)
        for builder, dist in dists:
            values, ok = _over_ties(_ties(dist.double()), te_c.of_row, value_of, shape)
            builder.put(te_rows[ok], values[ok])
    params_note = next((w for w in why_not if "parameter" in w), None) or (
        why_not[0] if why_not else "no test cloth has a known physical parameter"
    )
    why = why_not[0] if why_not else None
    out = [first.done(why), by_g0.done(why), by_params.done(params_note)]
    if not inverse and test.delta_mesh is not None:
        out.append(FloorPrediction("sensor", SENSOR_FLOOR, test.delta_mesh))
    return out


def forward_floors(
    train: FloorData,
    test: FloorData,
    *,
    param_stats: tuple[Tensor, Tensor] | None = None,
    param_names: Sequence[str] = (),
) -> list[FloorPrediction]:
    """The per-level mean, nearest-cloth-by-G0 and nearest-cloth-by-parameters floors of δG.

    ``param_stats`` is the train (mean, std) of the columns of ``params`` (the card's
    statistics); without it, or without a parameter that varies over the training cloths, the
    parameters floor comes back with ``pred=None`` and a ``note``. Test rows of an environment
    without training datapoints, and of a cloth with nothing to compare, are left unscored
    (``scored``).
    """
    return _floors(train, test, param_stats, param_names, inverse=False)


def inverse_floors(
    train: FloorData,
    test: FloorData,
    *,
    param_stats: tuple[Tensor, Tensor] | None = None,
    param_names: Sequence[str] = (),
) -> list[FloorPrediction]:
    """The train-mean-action floor and the nearest-cloth floors of the action (by G0, by
    parameters: the action of that cloth's training datapoint with the nearest δG); arguments as
    for :func:`forward_floors`, with the (N, 1) action as ``target``."""
    return _floors(train, test, param_stats, param_names, inverse=True)
