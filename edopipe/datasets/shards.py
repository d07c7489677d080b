"""An export read back: its Arrow IPC shards (each checked against the card before a view is
made), their columns as tensors without copies, and the card's normalisation statistics. The
torch datasets and whole-split tensors of :mod:`edopipe.datasets.torchdata` read through it."""

from __future__ import annotations

import bisect
import mmap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch
from torch import Tensor

from edopipe.datasets.card import (
    ENVIRONMENTS,
    EXPLORATION_ENV,
    DatasetCard,
    read_card,
    read_shard,
)
from edopipe.errors import CorruptFileError, DuplicateSampleError, UsageError, choice

_NP = {pa.float32(): np.float32, pa.int32(): np.int32, pa.int8(): np.int8, pa.float64(): np.float64}


class _Shard:
    """One Arrow IPC shard, mapped copy-on-write, with zero-copy column tensors."""

    def __init__(self, path: Path) -> None:
        self.path = path
        with open(path, "rb") as f:
            try:
                self._mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_COPY)
            except ValueError as err:
                raise CorruptFileError(f"{path} is empty; re-run `edopipe export`.") from err
        buf = pa.py_buffer(self._mm)
        self._base = buf.address
        self.batch = read_shard(buf, path)

    def __len__(self) -> int:
        return int(self.batch.num_rows)

    def column(self, name: str) -> pa.Array:
        """The Arrow column ``name``; raise CorruptFileError when it is not there."""
        if name not in self.batch.schema.names:
            raise CorruptFileError(
                f"{self.path} has no column {name!r}; re-run `edopipe export` with this edopipe."
            )
        return self.batch.column(name)

    def tensor(self, name: str, shape: Sequence[int], dtype_name: str | None = None) -> Tensor:
        """Column ``name`` as a (rows, *shape) tensor sharing memory with the mapped file.

        ``dtype_name`` is the card's dtype of the column (``float32``, ``dictionary<int8, ...>``).
        """
        arr = self.column(name)
        if isinstance(arr, pa.DictionaryArray):
            arr = arr.indices
        while pa.types.is_fixed_size_list(arr.type):
            if arr.null_count:
                raise CorruptFileError(f"{self.path}: column {name!r} has nulls.")
            arr = arr.flatten()
        if arr.type not in _NP or arr.null_count:
            raise CorruptFileError(
                f"{self.path}: column {name!r} has type {arr.type} with {arr.null_count} nulls; "
                "expected plain numbers."
            )
        dtype = np.dtype(_NP[arr.type])
        if dtype_name is not None:
            want = dtype_name.removeprefix("dictionary<").split(",")[0].strip()
            if np.dtype(want) != dtype:
                raise CorruptFileError(
                    f"{self.path}: column {name!r} holds {dtype}, but the card says {dtype_name}; "
                    "re-run `edopipe export`."
                )
        count = len(self) * int(np.prod(shape, dtype=np.int64))
        if len(arr) != count:
            raise CorruptFileError(
                f"{self.path}: column {name!r} holds {len(arr)} values, not {count} for shape "
                f"{list(shape)}; the card and the shard disagree, re-run `edopipe export`."
            )
        data = arr.buffers()[1]
        if data is None or count == 0:
            np_arr = np.zeros(count, dtype)
        else:
            offset = data.address - self._base + arr.offset * dtype.itemsize
            np_arr = np.frombuffer(self._mm, dtype=dtype, count=count, offset=offset)
        return torch.from_numpy(np_arr).view(len(self), *shape)


def _check_rows(
    shard: _Shard, samples: Sequence[str], split: str, where: Path, *, per_sample: bool = False
) -> None:
    """Every row's sample_id must be the split's sample at its sample_index.

    With ``per_sample`` the shard must hold exactly one row per sample, in sample order.
    """
    sid = shard.column("sample_id")
    idx = shard.column("sample_index")
    if len(shard) == 0 and not per_sample:
        return
    if len(shard) and (pc.max(idx).as_py() >= len(samples) or pc.min(idx).as_py() < 0):
        raise CorruptFileError(f"{shard.path}: a sample index is outside the {split} split.")
    names = pa.array(list(samples), pa.string())
    if len(shard) and not pc.all(pc.equal(sid, pc.take(names, idx))).as_py():
        stray = sorted(set(pc.filter(sid, pc.invert(pc.is_in(sid, names))).to_pylist()))
        if stray:
            raise DuplicateSampleError(
                f"{shard.path} holds sample(s) {', '.join(stray[:5])} that the card of {where} "
                f"does not list in the {split!r} split; a sample would be in two splits. "
                "Re-run `edopipe export`."
            )
        raise CorruptFileError(
            f"{shard.path}: sample ids and sample indices disagree; re-run `edopipe export`."
        )
    if per_sample and sid.to_pylist() != list(samples):
        raise CorruptFileError(
            f"{shard.path} does not hold the {len(samples)} samples of the {split!r} split in "
            f"order; re-run `edopipe export`."
        )


class _Column:
    """A column over several shards: item views and batched gathers."""

    def __init__(self, parts: Sequence[Tensor]) -> None:
        self.parts = list(parts)
        self.starts = [0]
        for p in self.parts:
            self.starts.append(self.starts[-1] + len(p))
        self.single = self.parts[0] if len(self.parts) == 1 else None

    def __len__(self) -> int:
        return self.starts[-1]

    def item(self, i: int) -> Tensor:
        if self.single is not None:
            return self.single[i]
        k = bisect.bisect_right(self.starts, i) - 1
        return self.parts[k][i - self.starts[k]]

    def take(self, idx: Tensor) -> Tensor:
        if self.single is not None:
            return self.single.index_select(0, idx)
        first = self.parts[0]
        out = torch.empty((len(idx), *first.shape[1:]), dtype=first.dtype)
        bounds = torch.tensor(self.starts[1:-1], dtype=torch.long)
        which = torch.bucketize(idx, bounds, right=True)
        for k in torch.unique(which).tolist():
            m = which == k
            out[m] = self.parts[k].index_select(0, idx[m] - self.starts[k])
        return out

    def whole(self) -> Tensor:
        return self.single if self.single is not None else torch.cat(self.parts)


def _affine_stat(s: Mapping[str, Any]) -> tuple[Tensor, Tensor]:
    """(mean, scale) of one card statistic: readers divide by ``scale`` (the std, or 1 where the
    export floored the channel); cards without it divide by the std, 1 where it is 0."""
    mean = torch.tensor(s["mean"], dtype=torch.float32)
    scale = s.get("scale")
    if scale is None:
        scale = [1.0 if not v else float(v) for v in s["std"]]
    return mean, torch.tensor(scale, dtype=torch.float32)


PER_ENVIRONMENT = ("positions", "delta", "force", "action")
"""The statistics that are per environment: each row is normalised with its own environment's."""


def statistics(directory: Path) -> dict[str, tuple[Tensor, Tensor]]:
    """Normalisation (mean, scale) tensors from the card, as the datasets apply them.

    ``positions``, ``delta``, ``force`` and ``action`` are per environment, as the paper
    normalises each dataset on its own: ``"<stat>/<env>"`` holds that environment's train-split
    (mean, scale), and ``"<stat>"`` stacks them over every environment code (shape (E, D), or
    (E,) for the action), to be indexed by a row's ``env``. ``explore_positions``,
    ``explore_forces`` and ``explore_actions`` come from the pull. ``x -> (x - mean) / scale``.
    """
    return _stats(read_card(Path(directory), check=False))


def _stats(card: DatasetCard) -> dict[str, tuple[Tensor, Tensor]]:
    st = card.statistics
    out: dict[str, tuple[Tensor, Tensor]] = {}
    for key in ("explore_positions", "explore_forces", "explore_actions"):
        out[key] = _affine_stat(st[key])
    by_env = st.get("by_environment", {})
    for key in ("positions", "delta", "force"):
        pooled = _affine_stat(st[key])
        rows = []
        for env in ENVIRONMENTS:
            own = by_env.get(env, {}).get(key)
            out[f"{key}/{env}"] = _affine_stat(own) if own and own.get("count") else pooled
            rows.append(out[f"{key}/{env}"])
        out[key] = (torch.stack([m for m, _ in rows]), torch.stack([c for _, c in rows]))
    mean = torch.zeros(len(ENVIRONMENTS))
    scale = torch.ones(len(ENVIRONMENTS))
    for env, s in st["action"].items():
        out[f"action/{env}"] = _affine_stat(s)
        mean[ENVIRONMENTS.index(env)] = out[f"action/{env}"][0][0]
        scale[ENVIRONMENTS.index(env)] = out[f"action/{env}"][1][0]
    out["action"] = (mean, scale)
    return out


def model_param_names(card: DatasetCard) -> tuple[str, ...]:
    """The physical properties the models use: those that vary over the train split.

    A property that is constant there tells no cloth from another, so OF does not read it, OS
    does not predict it and the probe does not score it (the card's ``model_param_names``;
    cards without it use every ``param_names``).
    """
    names = card.data.get("model_param_names", card.data.get("param_names", []))
    return tuple(str(k) for k in names)


class _Export:
    """One split of an export, opened and checked."""

    def __init__(self, directory: Path, split: str, *, verify: bool) -> None:
        self.directory = Path(directory)
        self.card = read_card(self.directory, check=True, sha256=verify)
        entry = self.card.split(split)
        self.split = split
        self.sample_ids: tuple[str, ...] = tuple(entry["samples"])
        shapes = self.card.data["shapes"]
        inter = shapes["interactions"]
        self.shards = [_Shard(self.directory / rel) for rel in entry["interactions"]]
        for s in self.shards:
            _check_rows(s, self.sample_ids, split, self.directory)
        # delta_mesh: the simulation mesh's δG beside a measured one, in exports that have it
        mesh = (("delta_mesh", "delta_mesh"),) if "delta_mesh" in inter else ()
        self.columns = {
            name: _Column(
                [s.tensor(col, inter[col]["shape"], inter[col]["dtype"]) for s in self.shards]
            )
            for name, col in (
                ("g0", "g0"),
                ("gt", "gt"),
                ("delta", "delta"),
                ("action", "action"),
                ("force", "force"),
                ("sample", "sample_index"),
                ("level", "level"),
                ("env", "environment"),
                *mesh,
            )
        }
        for k in ("sample", "level", "env"):  # tiny index columns: widened once, at open
            self.columns[k] = _Column([t.to(torch.long) for t in self.columns[k].parts])
        env_dict = self.shards[0].column("environment").dictionary.to_pylist()
        if env_dict != list(ENVIRONMENTS):
            raise CorruptFileError(
                f"{self.shards[0].path}: the environment codes are {env_dict}, not "
                f"{list(ENVIRONMENTS)}; re-run `edopipe export` with this edopipe."
            )
        explo = shapes["exploration"]
        self.explore_shard = _Shard(self.directory / entry["exploration"])
        _check_rows(self.explore_shard, self.sample_ids, split, self.directory, per_sample=True)
        self.explore = {
            k: self.explore_shard.tensor(k, explo[k]["shape"], explo[k]["dtype"])
            for k in ("graphs", "forces", "actions")
        }
        ps = _Shard(self.directory / entry["params"])
        _check_rows(ps, self.sample_ids, split, self.directory, per_sample=True)
        self.param_names: tuple[str, ...] = model_param_names(self.card)
        cols = [ps.tensor(k, []) for k in self.param_names]
        self.params = (
            torch.stack(cols, dim=1).to(torch.float32)
            if cols
            else torch.zeros((len(self.sample_ids), 0), dtype=torch.float32)
        )
        self.stats = _stats(self.card)
        self.envs: tuple[str, ...] = tuple(self.card.data["params"]["interaction_envs"])

    def env_code(self, env: str | None) -> int | None:
        """The environment code of ``env`` (None: every environment); raise UsageError when
        the export has no datapoints of it, naming those it has."""
        if env is None:
            return None
        if env == EXPLORATION_ENV:
            raise UsageError(
                f"{self.directory} has no {env} datapoints: the pull episodes are the "
                "exploration sequences (ExplorationDataset, or explore=T of an "
                f"InteractionDataset); give env as one of {', '.join(self.envs)}."
            )
        where = f"{self.directory}, split {self.split!r}"
        return ENVIRONMENTS.index(choice(env, self.envs, "environment", where, UsageError))
