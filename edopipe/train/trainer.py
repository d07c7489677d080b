"""The model and the training step: one call per epoch, no per-step host sync.

:class:`Trainer` holds the model, the paper's Adam (:func:`adam`), the lr scheduler and the
device-resident splits; :func:`forward` is the one place that feeds a batch of rows to a model
(the evaluation scores through it too). On the CPU a run is deterministic: one seeded
permutation per epoch (a function of seed and epoch only), and with a drawn T one seeded T per
batch (:func:`batch_T`), under ``torch.use_deterministic_algorithms(True)``
(:func:`deterministic`).
"""

from __future__ import annotations

import contextlib
import os
import random
from collections.abc import Iterator, Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from edopipe.errors import UsageError
from edopipe.model import EdoNet, InverseModel, Variant
from edopipe.runtime.allocator import tune_allocator
from edopipe.train.config import EVAL_CHUNK, TrainConfig
from edopipe.train.device import DeviceData
from edopipe.train.params import exploration_indices
from edopipe.train.schedule import make_scheduler, steps_per_epoch

__all__ = ["Trainer", "adam", "batch_T", "build_model", "deterministic", "forward"]


def build_model(config: TrainConfig) -> EdoNet | InverseModel:
    """A freshly initialised model of the config's variant (forward or inverse)."""
    return InverseModel(config.model) if config.inverse else EdoNet(config.model)


def forward(
    model: nn.Module, inverse: bool, d: DeviceData, idx: Tensor, obs: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
    """(prediction, target, params prediction, params target) of the rows ``idx``; ``obs``
    picks some of the observations ``d`` holds (default: all of them)."""
    s = d.sample.index_select(0, idx)
    og = d.obs_graphs.index_select(0, s) if d.obs_graphs is not None else None
    of = d.obs_forces.index_select(0, s) if d.obs_forces is not None else None
    if obs is not None and og is not None and of is not None:
        og, of = og.index_select(1, obs), of.index_select(1, obs)
    pt = d.params.index_select(0, s) if d.params is not None else None
    g0 = d.g0.index_select(0, idx)
    action = d.action.index_select(0, idx)
    if inverse:
        gt = d.gt.index_select(0, idx)
        inv = model(g0, gt, obs_graphs=og, obs_forces=of, params=pt)
        return inv.action, action, None, None
    out = model(g0, action, obs_graphs=og, obs_forces=of, params=pt)
    return out.delta, d.delta.index_select(0, idx), out.params_pred, pt


@contextlib.contextmanager
def deterministic(device: torch.device) -> Iterator[bool]:
    """Deterministic algorithms on the CPU (and on CUDA when cuBLAS is configured for it)."""
    before = torch.are_deterministic_algorithms_enabled()
    warn = torch.is_deterministic_algorithms_warn_only_enabled()
    want = device.type == "cpu" or bool(os.environ.get("CUBLAS_WORKSPACE_CONFIG"))
    if want:
        torch.use_deterministic_algorithms(True)
    try:
        yield want
    finally:
        torch.use_deterministic_algorithms(before, warn_only=warn)


def _epoch_seed(seed: int, epoch: int) -> int:
    return (int(seed) * 1_000_003 + int(epoch)) % (2**63 - 1)


def batch_T(seed: int, epoch: int, batches: int, T_values: range) -> list[int]:
    """The T of each training batch of an epoch, uniform on ``T_values``: a function of seed and
    epoch only, drawn from a generator of its own so that the batch order stays that of a
    fixed-T run."""
    rng = random.Random(_epoch_seed(seed, epoch) ^ 0x5EED_7)  # host-side: no device tensor
    return [rng.randrange(T_values.start, T_values.stop) for _ in range(batches)]


def adam(params: list[nn.Parameter], *, lr: float, weight_decay: float) -> torch.optim.Adam:
    """The paper's Adam, fused into one kernel where torch has it (CPU and CUDA), else foreach."""
    try:
        return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay, fused=True)
    except (RuntimeError, TypeError):  # a device or build without fused Adam
        return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay, foreach=True)


class Trainer:
    """Model, optimizer and device-resident splits; one call per epoch, no per-step host sync."""

    def __init__(
        self,
        model: nn.Module,
        config: TrainConfig,
        train: DeviceData,
        val: DeviceData | None,
        device: torch.device,
    ) -> None:
        self.model = model.to(device)
        self.config = config
        self.train_data = train
        self.val_data = val
        self.device = device
        self.aux = config.variant is Variant.OS and not config.inverse and config.os_weight > 0
        trainable = [p for p in self.model.parameters() if p.requires_grad]
        self.optimizer = adam(trainable, lr=config.lr, weight_decay=config.weight_decay)
        self.steps = steps_per_epoch(train.n, config.batch_size)
        self.scheduler = make_scheduler(  # None for a constant lr without warm-up
            self.optimizer,
            config.schedule,
            warmup_epochs=config.warmup_epochs,
            epochs=config.epochs,
            steps=self.steps,
        )
        self._obs_table: dict[int, Tensor] | None = None  # T -> the observations it reads
        if device.type == "cpu":
            tune_allocator()

    def _drawn_observations(self, epoch: int, batches: int) -> list[Tensor] | None:
        """With a drawn T, the observations each batch of the epoch reads: the train split holds
        every recorded one, and the config's rule picks T of them; None with a fixed T."""
        drawn, d = self.config.drawn_T, self.train_data
        if drawn is None or d.obs_graphs is None:
            return None
        length = int(d.obs_graphs.shape[1])
        if length < drawn.stop - 1:
            raise UsageError(
                f"T is drawn up to T_max = {drawn.stop - 1}, but the train data holds only "
                f"{length} observations per sample; prepare it with every recorded one."
            )
        if self._obs_table is None:  # built once, on the device: no copy inside later epochs
            rule = self.config.explore_sampling
            self._obs_table = {
                t: torch.tensor(exploration_indices(length, t, rule), device=self.device)
                for t in drawn
            }
        table = self._obs_table
        return [table[t] for t in batch_T(self.config.seed, epoch, batches, drawn)]

    def _losses(
        self, d: DeviceData, idx: Tensor, obs: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        pred, target, pp, pt = forward(self.model, self.config.inverse, d, idx, obs)
        main = F.mse_loss(pred, target)
        if self.aux and pp is not None and pt is not None:
            return main, F.mse_loss(pp, pt)
        return main, torch.zeros((), device=main.device)

    def train_epoch(self, epoch: int) -> Tensor:
        """One pass over the train split in a seeded order; device tensor [main, aux] means."""
        d = self.train_data
        self.model.train()
        gen = torch.Generator().manual_seed(_epoch_seed(self.config.seed, epoch))
        order = torch.randperm(d.n, generator=gen).to(self.device, non_blocking=True)
        sums = torch.zeros(2, device=self.device)
        weight = self.config.os_weight
        batches = order.split(self.config.batch_size)
        obs = self._drawn_observations(epoch, len(batches))
        for b, idx in enumerate(batches):
            self.optimizer.zero_grad(set_to_none=True)
            main, aux = self._losses(d, idx, None if obs is None else obs[b])
            loss = main + weight * aux if self.aux else main
            loss.backward()
            self.optimizer.step()
            if self.scheduler is not None:
                self.scheduler.step()
            sums += torch.stack([main.detach(), aux.detach()]) * idx.shape[0]
        return sums / max(d.n, 1)

    @torch.no_grad()
    def evaluate(self, d: DeviceData) -> Tensor:
        """Device tensor [main, aux] MSE over a whole split (every element weighted alike)."""
        self.model.eval()
        sums = torch.zeros(2, device=self.device)
        for idx in torch.arange(d.n, device=self.device).split(EVAL_CHUNK):
            main, aux = self._losses(d, idx)
            sums += torch.stack([main, aux]) * idx.shape[0]
        return sums / max(d.n, 1)

    def model_state(self) -> dict[str, Tensor]:
        """A CPU copy of the model's state, for a checkpoint."""
        return {k: v.detach().cpu().clone() for k, v in self.model.state_dict().items()}

    def opt_state(self) -> dict[str, Any]:
        """A CPU copy of the optimizer's state, for the last checkpoint."""
        return _to_cpu(self.optimizer.state_dict())  # type: ignore[no-any-return]

    def sched_state(self) -> dict[str, Any] | None:
        """A copy of the lr scheduler's state (plain data), None without a scheduler."""
        return None if self.scheduler is None else _to_cpu(self.scheduler.state_dict())


def _to_cpu(value: Any) -> Any:
    if isinstance(value, Tensor):
        return value.detach().cpu().clone()
    if isinstance(value, Mapping):
        return {k: _to_cpu(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(_to_cpu(v) for v in value)
    return value
