"""The PyTorch side of an export: Datasets, a batch loader and whole-split tensors.

Shards are memory-mapped copy-on-write and wrapped as tensors without copying: a column of a
shard is one ``torch.from_numpy`` view of the mapped Arrow buffer. Reading an item returns views;
``dataset[indices]`` (a list or tensor) gathers a whole batch, one gather per column, which is
what :func:`loader` does. Items are dicts of tensors, so a stock ``DataLoader(ds, batch_size=16)``
batches them with torch's default collate too. Writing into a returned view never reaches the
file, but changes what later reads of the same process see: clone before editing in place.

Every reader returns values normalised with the train statistics of the card unless given
``normalised=False`` (one default for :class:`InteractionDataset`, :class:`ExplorationDataset`
and :func:`load_split`). ``env`` is one of the export's interaction environments (its card's
``params.interaction_envs``); anything else is a UsageError naming them.

A directory that is not a complete export (no or altered ``dataset.json``, a shard missing or of
the wrong size, or with ``verify=True`` of the wrong SHA-256) is refused with an EdopipeError.
This module reads exports only (through :mod:`edopipe.datasets.card`), never the episode store.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset, Sampler

from edopipe.datasets.card import (
    DatasetCard,
    read_card,
)
from edopipe.datasets.shards import PER_ENVIRONMENT, _Export
from edopipe.errors import UsageError

__all__ = [
    "BatchIndices",
    "ExplorationDataset",
    "InteractionDataset",
    "SampleParams",
    "SplitTensors",
    "dataset_version",
    "load_split",
    "loader",
    "sample_params",
]


_FLOATS = ("g0", "gt", "delta", "action", "force")
_INDEX = ("sample", "env", "level")


def _as_index(indices: Sequence[int] | Tensor) -> Tensor:
    if isinstance(indices, Tensor) and indices.dtype == torch.long:
        return indices
    return torch.as_tensor(indices, dtype=torch.long)


class InteractionDataset(Dataset[dict[str, Tensor]]):
    """Datapoints (G0, a, Gt, δG, force) of one split, optionally of one environment.

    Items are dicts of tensors: ``g0``, ``gt``, ``delta`` (V, 3), ``action`` (), ``force`` (F,),
    ``sample`` (index into the split's exploration arrays), ``env`` (code), ``level``; with
    ``explore=T`` also ``explore_graphs`` (T, V, 3) and ``explore_forces`` (T, F) of the sample,
    with ``with_params`` its ground-truth ``params`` (P,). ``normalised`` applies the train
    statistics of the card. ``dataset[indices]`` (a list or tensor) gathers a whole batch.
    """

    def __init__(
        self,
        directory: Path,
        split: str,
        env: str | None = None,
        normalised: bool = True,
        *,
        explore: int | None = None,
        with_params: bool = False,
        verify: bool = False,
    ) -> None:
        self._args = (Path(directory), split, env, normalised)
        self._kw = {"explore": explore, "with_params": with_params, "verify": verify}
        self.export = _Export(Path(directory), split, verify=verify)
        self.normalised = normalised
        self.with_params = with_params
        code = self.export.env_code(env)
        self.env = env
        envs = self.export.columns["env"].whole()
        self._rows: Tensor | None = (
            None if code is None else torch.nonzero(envs == code).flatten().to(torch.long)
        )
        length = self.export.explore["graphs"].shape[1]
        if explore is not None and not 1 <= explore <= length:
            raise UsageError(f"explore must be between 1 and the recorded {length}, not {explore}.")
        self.explore = explore
        c = self.export.columns
        self._single = {k: c[k].single for k in (*_FLOATS, *_INDEX)}
        st = self.export.stats
        # x -> (x - mean) / scale as one fused x * a + b. Per-environment statistics are
        # indexed by each row's env code, or taken once when the dataset holds one environment.
        self._per_env = code is None
        self._affine: dict[str, tuple[Tensor, Tensor]] = {}
        v = self.export.columns["g0"].parts[0].shape[1]
        for key, stat in (
            ("g0", "positions"),
            ("gt", "positions"),
            ("delta", "delta"),
            ("force", "force"),
            ("action", "action"),
            ("explore_graphs", "explore_positions"),
            ("explore_forces", "explore_forces"),
        ):
            per_env = stat in PER_ENVIRONMENT
            if per_env and code is not None:
                mean, std = st[f"{stat}/{env}"]
                mean, std = (mean[0], std[0]) if stat == "action" else (mean, std)
            else:
                mean, std = st[stat]
            scale, shift = 1.0 / std, -mean / std
            if key in ("g0", "gt", "delta", "explore_graphs"):
                # expanded to (V, 3): a contiguous inner block vectorises, a trailing 3 does not
                lead = scale.shape[:-1]  # (E,) when indexed by env
                shape = (*lead, v, 3)
                scale = scale.unsqueeze(-2).expand(shape).contiguous()
                shift = shift.unsqueeze(-2).expand(shape).contiguous()
            self._affine[key] = (scale, shift)

    def __reduce__(self) -> tuple[Any, ...]:
        return (_rebuild, (type(self), self._args, self._kw))

    @property
    def sample_ids(self) -> tuple[str, ...]:
        """Sample ids of the split, indexed by the ``sample`` field."""
        return self.export.sample_ids

    @property
    def card(self) -> DatasetCard:
        """The dataset card."""
        return self.export.card

    def __len__(self) -> int:
        return len(self.export.columns["g0"]) if self._rows is None else len(self._rows)

    def _scale(
        self, key: str, x: Tensor, env: Tensor | None = None, inplace: bool = False
    ) -> Tensor:
        scale, shift = self._affine[key]
        if env is not None:
            scale, shift = scale[env], shift[env]
        if inplace:
            return torch.addcmul(shift, x, scale, out=x)
        return x * scale + shift

    def __getitem__(self, i: int | Sequence[int] | Tensor) -> dict[str, Tensor]:
        """Datapoint ``i``, or the batch of the datapoints ``i`` (a list or tensor)."""
        if not isinstance(i, int):
            return self._gather(i)
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"index {i} is out of range for {n} datapoints")
        i = i % n
        row = i if self._rows is None else int(self._rows[i])
        c = self.export.columns
        out = {k: c[k].item(row) for k in (*_FLOATS, *_INDEX)}
        if self.normalised:
            env = out["env"] if self._per_env else None
            for k in ("g0", "gt", "delta", "force", "action"):
                out[k] = self._scale(k, out[k], env)
        s = int(out["sample"])
        if self.explore is not None:
            g = self.export.explore["graphs"][s, : self.explore]
            f = self.export.explore["forces"][s, : self.explore]
            if self.normalised:
                g, f = self._scale("explore_graphs", g), self._scale("explore_forces", f)
            out["explore_graphs"], out["explore_forces"] = g, f
        if self.with_params:
            out["params"] = self.export.params[s]
        return out

    def _gather(self, indices: Sequence[int] | Tensor) -> dict[str, Tensor]:
        """A whole batch, gathered column by column."""
        idx = _as_index(indices)
        if self._rows is not None:
            idx = self._rows.index_select(0, idx)
        single = self._single
        if single["g0"] is not None:
            out = {k: t.index_select(0, idx) for k, t in single.items()}  # type: ignore[union-attr]
        else:
            c = self.export.columns
            out = {k: c[k].take(idx) for k in (*_FLOATS, *_INDEX)}
        if self.normalised:
            env = out["env"] if self._per_env else None
            for k in ("g0", "gt", "delta", "force", "action"):
                self._scale(k, out[k], env, inplace=True)
        if self.explore is not None or self.with_params:
            s = out["sample"]
            if self.explore is not None:
                x = self.export.explore
                g = x["graphs"][:, : self.explore].index_select(0, s)
                f = x["forces"][:, : self.explore].index_select(0, s)
                if self.normalised:
                    self._scale("explore_graphs", g, inplace=True)
                    self._scale("explore_forces", f, inplace=True)
                out["explore_graphs"], out["explore_forces"] = g, f
            if self.with_params:
                out["params"] = self.export.params.index_select(0, s)
        return out


class ExplorationDataset(Dataset[dict[str, Tensor]]):
    """The exploratory pull sequences of one split, one sample per item.

    Items: ``graphs`` (T, V, 3), ``forces`` (T, F), ``actions`` (T,), ``sample``; with
    ``with_params`` the ground-truth ``params`` (P,). ``T`` (default: the recorded length L)
    keeps the first T observations. ``dataset[indices]`` gathers a whole batch.
    """

    def __init__(
        self,
        directory: Path,
        split: str,
        normalised: bool = True,
        *,
        T: int | None = None,
        with_params: bool = False,
        verify: bool = False,
    ) -> None:
        self._args = (Path(directory), split, normalised)
        self._kw = {"T": T, "with_params": with_params, "verify": verify}
        self.export = _Export(Path(directory), split, verify=verify)
        length = self.export.explore["graphs"].shape[1]
        if T is not None and not 1 <= T <= length:
            raise UsageError(f"T must be between 1 and the recorded {length}, not {T}.")
        self.T = length if T is None else T
        self.normalised = normalised
        self.with_params = with_params
        st = self.export.stats
        self._affine = {
            k: (1.0 / st[stat][1], -st[stat][0] / st[stat][1])
            for k, stat in (
                ("graphs", "explore_positions"),
                ("forces", "explore_forces"),
                ("actions", "explore_actions"),
            )
        }
        v = self.export.explore["graphs"].shape[2]
        scale, shift = self._affine["graphs"]
        self._affine["graphs"] = (scale.expand(v, 3).contiguous(), shift.expand(v, 3).contiguous())

    def __reduce__(self) -> tuple[Any, ...]:
        return (_rebuild, (type(self), self._args, self._kw))

    @property
    def sample_ids(self) -> tuple[str, ...]:
        """Sample ids, in item order."""
        return self.export.sample_ids

    def __len__(self) -> int:
        return len(self.export.sample_ids)

    def _pick(self, idx: Tensor | int) -> dict[str, Tensor]:
        x = self.export.explore
        out = {}
        for k in ("graphs", "forces", "actions"):
            col = x[k][:, : self.T]
            v = col.index_select(0, idx) if isinstance(idx, Tensor) else col[idx]
            if self.normalised:
                scale, shift = self._affine[k]
                v = v * scale + shift
            out[k] = v
        return out

    def __getitem__(self, i: int | Sequence[int] | Tensor) -> dict[str, Tensor]:
        """Sample ``i``, or the batch of the samples ``i`` (a list or tensor)."""
        if not isinstance(i, int):
            return self._gather(i)
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"index {i} is out of range for {n} samples")
        i = i % n
        out = self._pick(i)
        out["sample"] = torch.tensor(i, dtype=torch.long)
        if self.with_params:
            out["params"] = self.export.params[i]
        return out

    def _gather(self, indices: Sequence[int] | Tensor) -> dict[str, Tensor]:
        """A whole batch of samples."""
        idx = _as_index(indices)
        out = self._pick(idx)
        out["sample"] = idx
        if self.with_params:
            out["params"] = self.export.params.index_select(0, idx)
        return out


def _rebuild(cls: Any, args: tuple[Any, ...], kw: Mapping[str, Any]) -> Any:
    return cls(*args, **kw)


class BatchIndices(Sampler[Tensor]):
    """Index tensors of whole batches, reshuffled each epoch from a seeded generator."""

    def __init__(
        self,
        n: int,
        batch_size: int,
        *,
        shuffle: bool = True,
        seed: int = 0,
        drop_last: bool = False,
    ) -> None:
        if batch_size < 1:
            raise UsageError(f"The batch size must be at least 1, not {batch_size}.")
        self.n, self.batch_size, self.shuffle, self.drop_last = n, batch_size, shuffle, drop_last
        self.generator = torch.Generator().manual_seed(seed)

    def __len__(self) -> int:
        full, rest = divmod(self.n, self.batch_size)
        return full + (1 if rest and not self.drop_last else 0)

    def __iter__(self) -> Iterator[Tensor]:
        if len(self) == 0:
            return
        order = (
            torch.randperm(self.n, generator=self.generator)
            if self.shuffle
            else torch.arange(self.n)
        )
        yield from order[: len(self) * self.batch_size].split(self.batch_size)


def loader(
    dataset: InteractionDataset | ExplorationDataset,
    batch_size: int = 8,
    *,
    shuffle: bool = True,
    seed: int = 0,
    drop_last: bool = False,
    **kwargs: Any,
) -> DataLoader[Any]:
    """A DataLoader yielding batched dicts: one gather per column per batch, seeded shuffle.

    A stock ``DataLoader(dataset, batch_size=...)`` gives the same batches through torch's
    default collate, one item at a time.
    """
    sampler = BatchIndices(
        len(dataset), batch_size, shuffle=shuffle, seed=seed, drop_last=drop_last
    )
    return DataLoader(dataset, batch_size=None, sampler=sampler, **kwargs)


class SplitTensors(NamedTuple):
    """A whole split as tensors, for trainers that keep every datapoint resident on a device."""

    g0: Tensor  # (N, V, 3)
    gt: Tensor  # (N, V, 3)
    delta: Tensor  # (N, V, 3)
    action: Tensor  # (N,)
    force: Tensor  # (N, F)
    sample: Tensor  # (N,) index into the explore_* and params rows
    explore_graphs: Tensor  # (S, L, V, 3)
    explore_forces: Tensor  # (S, L, F)
    params: Tensor  # (S, P), ground truth, for the oracle baselines and probes only
    sample_ids: tuple[str, ...]  # (S,)
    env: Tensor  # (N,) environment codes, index into edopipe.datasets.card.ENVIRONMENTS
    level: Tensor  # (N,) action level
    # (N, V, 3) the simulation mesh's δG where the export has it (graphs measured by a
    # simulated sensor), normalised as delta: the truth of the sensor floor; else None
    delta_mesh: Tensor | None = None


def load_split(
    directory: Path,
    split: str,
    env: str | None = None,
    device: torch.device | str | None = None,
    *,
    normalised: bool = True,
    verify: bool = False,
) -> SplitTensors:
    """Every datapoint of ``split`` (of ``env``) as whole tensors, on ``device`` if given.

    On the CPU, with no ``env`` filter and raw values, the tensors map the shards (no copy).
    """
    ex = _Export(Path(directory), split, verify=verify)
    c = {k: col.whole() for k, col in ex.columns.items()}
    code = ex.env_code(env)
    if code is not None:
        rows = torch.nonzero(c["env"] == code).flatten()
        c = {k: v.index_select(0, rows) for k, v in c.items()}
    xg, xf = ex.explore["graphs"], ex.explore["forces"]
    if normalised:
        st = ex.stats

        def norm(x: Tensor, stat: str) -> Tensor:
            mean, std = st[stat]
            scale, shift = 1.0 / std, -mean / std
            if stat in PER_ENVIRONMENT:  # each row with its own environment's statistics
                scale, shift = scale[c["env"]], shift[c["env"]]
                if x.dim() == 3:  # (N, V, 3) graphs
                    scale, shift = scale.unsqueeze(1), shift.unsqueeze(1)
            return x * scale + shift

        c["g0"], c["gt"] = norm(c["g0"], "positions"), norm(c["gt"], "positions")
        c["delta"], c["force"] = norm(c["delta"], "delta"), norm(c["force"], "force")
        if "delta_mesh" in c:
            c["delta_mesh"] = norm(c["delta_mesh"], "delta")
        c["action"] = norm(c["action"], "action")
        xg, xf = norm(xg, "explore_positions"), norm(xf, "explore_forces")

    def dev(t: Tensor) -> Tensor:
        return t if device is None else t.to(device)

    return SplitTensors(
        g0=dev(c["g0"]),
        gt=dev(c["gt"]),
        delta=dev(c["delta"]),
        action=dev(c["action"]),
        force=dev(c["force"]),
        sample=dev(c["sample"].to(torch.long)),
        explore_graphs=dev(xg),
        explore_forces=dev(xf),
        params=dev(ex.params),
        sample_ids=ex.sample_ids,
        env=dev(c["env"].to(torch.long)),
        level=dev(c["level"].to(torch.long)),
        delta_mesh=dev(c["delta_mesh"]) if "delta_mesh" in c else None,
    )


class SampleParams(NamedTuple):
    """The physical properties of a split's samples, without loading their datapoints."""

    sample_ids: tuple[str, ...]  # (S,)
    names: tuple[str, ...]  # (P,) the card's param_names
    params: Tensor  # (S, P) float32, NaN where a sample lacks a property
    present: Tensor  # (S,) bool: the sample has datapoints (of ``env`` when one is given)


def sample_params(directory: Path, split: str, env: str | None = None) -> SampleParams:
    """The ground-truth parameters of ``split`` and which of its samples have ``env`` datapoints.

    Only the small index columns of the mapped shards are read.
    """
    ex = _Export(Path(directory), split, verify=False)
    sample = ex.columns["sample"].whole()
    code = ex.env_code(env)
    if code is not None:
        sample = sample[ex.columns["env"].whole() == code]
    present = torch.zeros(len(ex.sample_ids), dtype=torch.bool)
    present[sample] = True
    return SampleParams(ex.sample_ids, ex.param_names, ex.params, present)


def dataset_version(directory: Path) -> str:
    """The content id (``version_id``) of the export in ``directory``, after checking it is
    complete; the same for the same data under any edopipe version."""
    return read_card(Path(directory), check=True).version_id
