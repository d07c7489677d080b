"""Ground truth is optional: which models need physical properties, and the cloths that have them.

Real recordings often lack physical properties (stiffness, bending...) in their manifest. The
export writes NaN where a sample lacks one and lists in ``param_names`` every property any
sample has (none at all: an empty list). NC, EDO-Net and EDO1 read no properties: they train and
are evaluated on every sample. OF and OI are conditioned on them, a forward OS is supervised
with them, and the evaluation's probe of z decodes them: these use only the samples that have
every property of ``param_names``, in every split, and say how many. On an export that records
none they are refused (``edopipe train``), or skipped and listed as not trained (a pipeline's
train stage, through :data:`NOT_TRAINED_NAME`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from edopipe.datasets.card import DatasetCard
from edopipe.datasets.shards import model_param_names
from edopipe.datasets.torchdata import SplitTensors, sample_params
from edopipe.errors import CorruptFileError, InputError, UsageError
from edopipe.io.atomic import write_bytes_atomic
from edopipe.io.jsonio import dump_json, read_json
from edopipe.model import Variant

__all__ = [
    "NOT_TRAINED",
    "NOT_TRAINED_NAME",
    "Coverage",
    "cloths",
    "complete",
    "coverage",
    "needs_ground_truth",
    "no_cloths_error",
    "no_properties_message",
    "not_probed",
    "read_not_trained",
    "records_properties",
    "require",
    "restrict",
    "used_in_run",
    "write_not_trained",
]

NOT_TRAINED_NAME = "not_trained.json"
NOT_TRAINED_SCHEMA = "edopipe.not_trained"
NOT_TRAINED = "not trained: the export has no physical properties"


def needs_ground_truth(variant: Variant | str, inverse: bool = False) -> bool:
    """Whether a model or its loss reads the physical properties: OF, OI and the forward OS.

    An unknown variant name gives False, so that the trainer refuses it with its own message.
    """
    if isinstance(variant, Variant):
        var = variant
    else:
        try:
            var = Variant(str(variant).upper())
        except ValueError:
            return False
    return var.uses_params or (var is Variant.OS and not inverse)


def records_properties(card: DatasetCard) -> bool:
    """Whether the export has a physical property the models can use (one that varies)."""
    return bool(model_param_names(card))


def no_properties_message(dataset_dir: Path, label: str) -> str:
    """The refusal of a model that needs physical properties on an export that has none."""
    return (
        f"The export {dataset_dir} records no physical properties, which the {label} model "
        "needs: add `physical = {...}` to the recordings' manifest entries and re-ingest them, "
        "or train NC, EDO or EDO1 on this export instead."
    )


def complete(params: Tensor) -> Tensor:
    """(S,) True where a sample has every property: a finite value in each of the P columns."""
    if params.shape[1] == 0:
        return torch.zeros(params.shape[0], dtype=torch.bool, device=params.device)
    return torch.isfinite(params).all(dim=1)


def restrict(st: SplitTensors) -> SplitTensors:
    """The datapoints and samples of ``st`` that have every physical property, re-indexed."""
    keep = complete(st.params)
    if bool(keep.all()):
        return st
    new_index = torch.cumsum(keep.to(torch.long), 0) - 1
    rows = torch.nonzero(keep.index_select(0, st.sample)).flatten()
    samples = torch.nonzero(keep).flatten()
    flags = keep.cpu().tolist()

    def take(t: Tensor) -> Tensor:
        return t.index_select(0, rows)

    return SplitTensors(
        g0=take(st.g0),
        gt=take(st.gt),
        delta=take(st.delta),
        action=take(st.action),
        force=take(st.force),
        sample=new_index.index_select(0, take(st.sample)),
        explore_graphs=st.explore_graphs.index_select(0, samples),
        explore_forces=st.explore_forces.index_select(0, samples),
        params=st.params.index_select(0, samples),
        sample_ids=tuple(s for s, f in zip(st.sample_ids, flags, strict=True) if f),
        env=take(st.env),
        level=take(st.level),
    )


def _split_word(split: str) -> str:
    return "training" if split == "train" else split


@dataclass(frozen=True)
class Coverage:
    """How many cloths (samples with datapoints) of each split have every physical property."""

    label: str  # the model, e.g. OF
    names: tuple[str, ...]  # the properties it needs: the export's param_names
    counts: Mapping[str, tuple[int, int]]  # split -> (cloths with every property, cloths)

    @property
    def partial(self) -> bool:
        """Whether some cloth of some split lacks a property (and is left out)."""
        return any(k < n for k, n in self.counts.values())

    def line(self) -> str:
        """One sentence: how many samples the model uses, per split, and how many it leaves out."""
        props = f"physical properties ({', '.join(self.names)})"
        k, n = self.counts.get("train", (0, 0))
        others = [(s, c) for s, c in self.counts.items() if s != "train"]
        if not self.partial:
            rest = f" ({', '.join(f'{c[1]} {s}' for s, c in others)})" if others else ""
            return f"{self.label} uses all {n} training samples{rest}: each has all {props}."
        rest = f" ({', '.join(f'{c[0]} of {c[1]} {s}' for s, c in others)})" if others else ""
        lacking = [
            f"{c[1] - c[0]} {_split_word(s)} sample{'' if c[1] - c[0] == 1 else 's'}"
            for s, c in self.counts.items()
            if c[0] < c[1]
        ]
        total = sum(c[1] - c[0] for c in self.counts.values())
        verb = "lacks" if total == 1 else "lack"
        listed = (
            lacking[0] if len(lacking) == 1 else ", ".join(lacking[:-1]) + " and " + lacking[-1]
        )
        return (
            f"{self.label} uses the {k} of {n} training samples{rest} that have all {props}; "
            f"{listed} {verb} them."
        )

    def to_dict(self) -> dict[str, Any]:
        """The run card's record: the properties, and the samples used of each split."""
        return {
            "needed": True,
            "param_names": list(self.names),
            "samples": {s: {"used": k, "of": n} for s, (k, n) in self.counts.items()},
            "note": self.line(),
        }


def coverage(dataset_dir: Path, card: DatasetCard, label: str, env: str | None) -> Coverage:
    """Per split of the export, its cloths of ``env`` and those with every physical property."""
    counts: dict[str, tuple[int, int]] = {}
    names: tuple[str, ...] = ()
    order = [str(s) for s in card.data.get("split_names", []) if s in card.splits]
    for split in dict.fromkeys([*order, *card.splits]):  # train, val, test as split
        sp = sample_params(dataset_dir, split, env)
        names = sp.names
        ok = complete(sp.params) & sp.present
        counts[split] = (int(ok.sum()), int(sp.present.sum()))
    return Coverage(label, tuple(str(n) for n in names), counts)


def require(
    dataset_dir: Path,
    card: DatasetCard,
    label: str,
    env: str | None,
    splits: Sequence[str],
) -> Coverage:
    """Refuse an export without physical properties, or one of ``splits`` left empty by them."""
    if not records_properties(card):
        raise UsageError(no_properties_message(dataset_dir, label))
    cov = coverage(dataset_dir, card, label, env)
    for split in dict.fromkeys(splits):
        k, n = cov.counts.get(split, (0, 0))
        if k == 0:
            val = split != "train"
            raise no_cloths_error(
                dataset_dir,
                split,
                n,
                cov.names,
                f"{label} cannot be {'validated' if val else 'trained'} on that split",
                ", or pass val_split='train' to select on the train loss" if val else "",
            )
    return cov


def no_cloths_error(
    dataset_dir: Path, split: str, n: int, names: Sequence[str], consequence: str, alt: str = ""
) -> InputError:
    """The refusal of a split left with no cloth by the need for every physical property."""
    return InputError(
        f"None of the {n} {split!r} samples of {dataset_dir} has all the physical properties "
        f"({', '.join(names)}), so {consequence}; add them to those samples' manifest entries "
        f"and re-ingest{alt}."
    )


def cloths(used: int, of: int) -> str:
    """'4' when every cloth is used, else '3 of 4'."""
    return str(of) if used == of else f"{used} of {of}"


def used_in_run(card: Mapping[str, Any]) -> str:
    """The cloths a run used, from its run card: 'all', or e.g. 'train 3 of 4, test 1 of 2'."""
    gt = card.get("ground_truth") or {}
    if not gt.get("needed"):
        return "all"
    used = gt["samples"]
    order = sorted(used, key=lambda s: (["train", "val", "test", s].index(s), s))
    return ", ".join(f"{s} {cloths(used[s]['used'], used[s]['of'])}" for s in order)


def not_probed(card: DatasetCard, params: Mapping[str, Tensor]) -> str | None:
    """Why z cannot be probed on these splits' ``params`` (split -> (S, P)), else None."""
    if not records_properties(card):
        return "the export records no physical properties"
    for split, p in params.items():
        if not bool(complete(p).any()):
            return f"none of the {p.shape[0]} {split} cloths has every physical property"
    return None


def write_not_trained(out_dir: Path, runs: Sequence[Mapping[str, Any]]) -> Path:
    """Record the runs a train stage skipped (name, variant, env, label, reason)."""
    path = Path(out_dir) / NOT_TRAINED_NAME
    obj = {"schema": NOT_TRAINED_SCHEMA, "runs": [dict(r) for r in runs]}
    write_bytes_atomic(path, dump_json(obj), overwrite=True)
    return path


def read_not_trained(path: Path) -> list[dict[str, Any]]:
    """The runs recorded by :func:`write_not_trained`."""
    obj = read_json(Path(path), NOT_TRAINED_NAME)
    runs = obj.get("runs")
    if obj.get("schema") != NOT_TRAINED_SCHEMA or not isinstance(runs, list):
        raise CorruptFileError(f"{path} is not an edopipe record of runs not trained.")
    return [dict(r) for r in runs]
