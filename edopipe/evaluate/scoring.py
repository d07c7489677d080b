"""Runs, their test data and their scores: every MSE of the report is computed here.

A run is scored on the split of the export it was trained on, per cloth (:func:`cloth_mse`:
the MSE over a cloth's datapoints, nodes and axes), then mean ± population std across cloths
(:func:`spread`). The reference floors (:func:`score_floors`) go through the same tensors and
the same per-cloth averaging.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from edopipe.datasets.card import CARD_NAME, DatasetCard, read_card
from edopipe.datasets.shards import model_param_names
from edopipe.datasets.torchdata import SplitTensors, load_split
from edopipe.errors import InputError
from edopipe.evaluate.floors import FloorData, FloorPrediction, forward_floors, inverse_floors
from edopipe.train.config import EVAL_CHUNK, TrainConfig, display_name
from edopipe.train.device import DeviceData, param_statistics, prepare_data
from edopipe.train.groundtruth import needs_ground_truth, no_cloths_error, restrict
from edopipe.train.params import exploration_indices
from edopipe.train.runs import LoadedRun
from edopipe.train.trainer import forward

__all__ = [
    "ClothScores",
    "Data",
    "Floor",
    "Run",
    "cloth_ids",
    "cloth_mse",
    "find_dataset",
    "predict",
    "run_role",
    "score",
    "score_floors",
    "spread",
]


@dataclass(frozen=True)
class Run:
    loaded: LoadedRun
    dataset_dir: Path
    role: str  # generalisation, transfer, inverse

    @property
    def cfg(self) -> TrainConfig:
        return self.loaded.config

    @property
    def env(self) -> str:
        return str(self.cfg.env) if self.cfg.env is not None else "all"


def find_dataset(run_dir: Path, card: Mapping[str, Any], candidates: Sequence[Path]) -> Path:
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


def run_role(loaded: LoadedRun) -> str:
    cfg = loaded.config
    if cfg.inverse:
        return "inverse"
    init = cfg.init_from
    if init and init.get("env") != cfg.env:
        return "transfer"
    return "generalisation"


class Data:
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

    def scored_split(self, run: Run, split: str) -> SplitTensors:
        """The split as ``run`` is scored on it: only the cloths with every physical property
        when its model needs them (an :class:`InputError` when none has)."""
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
        return st

    def prepared(self, run: Run, split: str, T: int | None = None) -> DeviceData:
        cfg = run.cfg
        st = self.scored_split(run, split)
        t = cfg.T if T is None else T
        idx = (
            exploration_indices(self.length(run.dataset_dir), t, cfg.explore_sampling)
            if cfg.uses_observations
            else None
        )
        pnorm = param_statistics(self.card(run.dataset_dir)) if cfg.variant.uses_params else None
        return prepare_data(st, indices=idx, params_norm=pnorm, device=self.device)


@torch.no_grad()
def predict(run: Run, d: DeviceData) -> tuple[Tensor, Tensor]:
    """Predictions and targets of every datapoint (δG, or the action for inverse models),
    through the trainer's own :func:`edopipe.train.forward`, in chunks of ``EVAL_CHUNK``."""
    preds = [
        forward(run.loaded.model, run.cfg.inverse, d, idx)[0]
        for idx in torch.arange(d.n, device=d.g0.device).split(EVAL_CHUNK)
    ]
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


def cloth_mse(pred: Tensor, target: Tensor, sample: Tensor) -> Tensor:
    """Per cloth present, in sample order: the MSE over its datapoints, nodes and axes.

    Models and floors are both scored through here.
    """
    err = (pred - target).pow(2).flatten(1).mean(1)
    return _per_sample(err, sample)


def cloth_ids(sample: Tensor, ids: Sequence[str]) -> tuple[str, ...]:
    """The sample ids of the cloths :func:`cloth_mse` scores, in its order: those of ``ids``
    (a split's sample ids) that ``sample`` (each datapoint's index into them) holds."""
    return tuple(ids[i] for i in torch.unique(sample).cpu().tolist())


def spread(per: Tensor) -> tuple[float, float]:
    """Mean and population std across cloths (NaN without any)."""
    if not per.numel():
        return math.nan, math.nan
    return float(per.mean()), float(per.std(unbiased=False))


@dataclass(frozen=True)
class ClothScores:
    """One model's or floor's MSE per cloth scored, and the cloths' sample ids, in one order."""

    per: Tensor  # (k,) float64
    cloths: tuple[str, ...]  # (k,) the sample ids
    samples_of: int | None  # the split's cloths, when fewer than all were scored

    def pairs(self) -> tuple[tuple[str, float], ...]:
        """(sample id, MSE) of every cloth scored."""
        return tuple(zip(self.cloths, (float(x) for x in self.per), strict=True))


def score(run: Run, data: Data, split: str) -> ClothScores:
    """The per-cloth MSEs of a run, and (when restricted to the cloths with properties) how
    many cloths the split has."""
    d = data.prepared(run, split)
    pred, target = predict(run, d)
    per = cloth_mse(pred, target, d.sample)
    cloths = cloth_ids(d.sample, data.scored_split(run, split).sample_ids)
    of = None
    if needs_ground_truth(run.cfg.variant, run.cfg.inverse):
        full = len(set(data.split(run.dataset_dir, split, run.cfg.env).sample.tolist()))
        of = full if full != per.numel() else None
    return ClothScores(per, cloths, of)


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
        delta_mesh=None if st.delta_mesh is None else st.delta_mesh.to(dev),
    )


@dataclass(frozen=True)
class Floor:
    """One floor scored on one (export, env, split): per-cloth MSEs, or why it was not."""

    prediction: FloorPrediction
    scores: ClothScores | None  # None when the floor was not computed


def score_floors(
    data: Data, dataset_dir: Path, env: str | None, split: str, inverse: bool
) -> list[Floor]:
    """The floors of one export, environment and split, scored as :func:`score` scores a run."""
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
            out.append(Floor(f, None))
            continue
        pred, target, sample = f.pred, test_fd.target, test_fd.sample
        if f.scored is not None:
            rows = torch.nonzero(f.scored).flatten()
            pred, target, sample = (x.index_select(0, rows) for x in (pred, target, sample))
        per = cloth_mse(pred, target, sample)
        ids = cloth_ids(sample, test_st.sample_ids)
        out.append(Floor(f, ClothScores(per, ids, cloths if per.numel() != cloths else None)))
    return out
