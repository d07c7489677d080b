"""Device-resident data: a split as the trainer and the evaluation hold it, normalised.

Every datapoint of a split stays on the device for the whole run, so an epoch gathers its
batches by index with no host transfer; :func:`param_statistics` gives the train-split
normalisation of the physical parameters from the dataset card.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from edopipe.datasets.card import DatasetCard
from edopipe.datasets.shards import model_param_names
from edopipe.datasets.torchdata import SplitTensors

__all__ = ["DeviceData", "param_statistics", "prepare_data"]


class DeviceData(NamedTuple):
    """One split as the trainer holds it on the device (normalised)."""

    g0: Tensor  # (N, V, 3)
    gt: Tensor  # (N, V, 3)
    delta: Tensor  # (N, V, 3)
    action: Tensor  # (N, 1)
    sample: Tensor  # (N,) into the per-sample rows below
    obs_graphs: Tensor | None  # (S, T, V, 3)
    obs_forces: Tensor | None  # (S, T, F)
    params: Tensor | None  # (S, P) normalised ground truth
    n: int


def prepare_data(
    split: SplitTensors,
    *,
    indices: list[int] | None,
    params_norm: tuple[Tensor, Tensor] | None,
    device: torch.device,
) -> DeviceData:
    """Move a (normalised) split to ``device``, keeping only the chosen observations."""
    obs_g = obs_f = params = None
    if indices is not None:
        idx = torch.tensor(indices, dtype=torch.long)
        obs_g = split.explore_graphs.index_select(1, idx).to(device).contiguous()
        obs_f = split.explore_forces.index_select(1, idx).to(device).contiguous()
    if params_norm is not None:
        mean, std = params_norm
        params = ((split.params.to(torch.float32) - mean) / std).to(device)
    return DeviceData(
        g0=split.g0.to(device).contiguous(),
        gt=split.gt.to(device).contiguous(),
        delta=split.delta.to(device).contiguous(),
        action=split.action.to(device).reshape(-1, 1).contiguous(),
        sample=split.sample.to(device),
        obs_graphs=obs_g,
        obs_forces=obs_f,
        params=params,
        n=int(split.g0.shape[0]),
    )


def param_statistics(card: DatasetCard) -> tuple[Tensor, Tensor]:
    """Train-split (mean, std) of the physical parameters the models use (those that vary over
    the train split, :func:`edopipe.datasets.shards.model_param_names`), from the card."""
    st = card.statistics.get("params", {})
    names = [str(k) for k in card.data.get("param_names", [])]
    keep = [names.index(k) for k in model_param_names(card)]
    mean = [0.0 if st["mean"][j] is None else float(st["mean"][j]) for j in keep]
    std = [1.0 if not st["std"][j] else float(st["std"][j]) for j in keep]
    return torch.tensor(mean, dtype=torch.float32), torch.tensor(std, dtype=torch.float32)
