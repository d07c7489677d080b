"""Learning-rate schedules of a training run, built from :mod:`torch.optim.lr_scheduler`.

Three schedules, each with a linear warm-up of ``warmup_epochs`` epochs (W optimiser steps),
stepped once per optimiser step (S steps in a run: epochs x ceil(train datapoints / batch)):

``constant``
    lr throughout; with a warm-up, :class:`~torch.optim.lr_scheduler.LinearLR` from
    lr / (W + 1) to lr over the first W steps, then lr. No warm-up: no scheduler at all, which
    is exactly the training of an edopipe without schedules.
``cosine``
    the warm-up (LinearLR), then :class:`~torch.optim.lr_scheduler.CosineAnnealingLR` from lr
    down to its floor ``COSINE_FLOOR`` x lr at the end of the run, chained with
    :class:`~torch.optim.lr_scheduler.SequentialLR`.
``onecycle``
    :class:`~torch.optim.lr_scheduler.OneCycleLR` (two phases, linear anneal): from
    lr / ``ONECYCLE_DIV`` linearly up to lr at the last of the W warm-up steps (OneCycleLR's
    ``pct_start`` = W / S), then linearly down to
    lr / (``ONECYCLE_DIV`` x ``ONECYCLE_FINAL_DIV``); Adam's beta1 cycles 0.95 -> 0.85 -> 0.95
    against it (the library's momentum cycling).

The default warm-up (``warmup_epochs=None``) is :func:`default_warmup`: none for ``constant``,
5 % of the epochs for ``cosine`` and 30 % (OneCycleLR's own ``pct_start``) for ``onecycle``.
Cosine and onecycle span the whole run, so a run with them resumes only with its own epochs.
Every scheduler here is deterministic and keeps its state in plain data (``state_dict``), which
the last checkpoint carries.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch.optim.lr_scheduler import (
    CosineAnnealingLR,
    LinearLR,
    LRScheduler,
    OneCycleLR,
    SequentialLR,
)

from edopipe.core.choices import SCHEDULES
from edopipe.errors import UsageError
from edopipe.train.params import train_default

__all__ = [
    "COSINE_FLOOR",
    "DEFAULT_SCHEDULE",
    "ONECYCLE_DIV",
    "ONECYCLE_FINAL_DIV",
    "SCHEDULES",
    "check_schedule",
    "check_warmup",
    "default_warmup",
    "describe",
    "has_horizon",
    "make_scheduler",
    "steps_per_epoch",
]

DEFAULT_SCHEDULE = train_default("schedule")
COSINE_FLOOR = 0.01  # the cosine schedule ends at 1 % of lr
ONECYCLE_DIV = 25.0  # OneCycleLR's div_factor: it starts at lr / 25
ONECYCLE_FINAL_DIV = 1e4  # OneCycleLR's final_div_factor: it ends at lr / 25e4
_WARMUP_SHARE = {"constant": 0.0, "cosine": 0.05, "onecycle": 0.3}


def check_schedule(name: object) -> str:
    """The schedule's name, or a UsageError naming the known ones."""
    if not isinstance(name, str) or name not in SCHEDULES:
        raise UsageError(f"Unknown lr schedule {name!r}; use one of {', '.join(SCHEDULES)}.")
    return name


def has_horizon(name: str) -> bool:
    """Whether the schedule spans the whole run (so its lr depends on the number of epochs)."""
    return name != "constant"


def default_warmup(name: str, epochs: int) -> int:
    """The warm-up epochs of ``warmup_epochs=None``: 0 / 5 % / 30 % of the epochs."""
    return round(_WARMUP_SHARE[check_schedule(name)] * epochs)


def check_warmup(name: str, warmup_epochs: object, epochs: int) -> None:
    """A UsageError unless ``warmup_epochs`` fits the schedule and the run's epochs."""
    if not isinstance(warmup_epochs, int) or isinstance(warmup_epochs, bool) or warmup_epochs < 0:
        raise UsageError(f"warmup_epochs must be a non-negative integer, not {warmup_epochs!r}.")
    if has_horizon(name) and warmup_epochs >= epochs:
        raise UsageError(
            f"warmup_epochs = {warmup_epochs} leaves no epoch for the {name} schedule to decay "
            f"in ({epochs} epochs); use fewer warm-up epochs than epochs."
        )
    if warmup_epochs > epochs:
        raise UsageError(
            f"warmup_epochs = {warmup_epochs} is longer than the run ({epochs} epochs)."
        )


def steps_per_epoch(datapoints: int, batch_size: int) -> int:
    """Optimiser steps of one epoch: ceil(datapoints / batch_size)."""
    return max(1, math.ceil(datapoints / batch_size))


def make_scheduler(
    optimizer: torch.optim.Optimizer,
    name: str,
    *,
    warmup_epochs: int,
    epochs: int,
    steps: int,
) -> LRScheduler | None:
    """The scheduler of ``name`` over ``epochs`` x ``steps`` optimiser steps, or None.

    None for ``constant`` without a warm-up: the optimiser then keeps its lr untouched. Call
    ``step()`` after every optimiser step.
    """
    check_schedule(name)
    check_warmup(name, warmup_epochs, epochs)
    total, warm = epochs * steps, warmup_epochs * steps
    lr = float(optimizer.param_groups[0]["lr"])  # before any scheduler below changes it
    if name == "onecycle":
        return OneCycleLR(
            optimizer,
            max_lr=lr,
            total_steps=total,
            pct_start=warm / total,
            anneal_strategy="linear",
            div_factor=ONECYCLE_DIV,
            final_div_factor=ONECYCLE_FINAL_DIV,
        )
    warmup = LinearLR(optimizer, 1.0 / (warm + 1), 1.0, total_iters=warm) if warm else None
    if name == "constant":
        return warmup
    cosine = CosineAnnealingLR(optimizer, T_max=total - warm, eta_min=COSINE_FLOOR * lr)
    if warmup is None:
        return cosine
    return SequentialLR(optimizer, [warmup, cosine], milestones=[warm])


def describe(name: str, warmup_epochs: int, epochs: int, steps: int, lr: float) -> dict[str, Any]:
    """The schedule as the run card records it (plain data)."""
    total, warm = epochs * steps, warmup_epochs * steps
    base: dict[str, Any] = {
        "name": name,
        "warmup_epochs": warmup_epochs,
        "warmup_steps": warm,
        "steps_per_epoch": steps,
        "total_steps": total,
        "stepped": "after every optimiser step",
        "peak_lr": lr,
    }
    if name == "constant":
        base["torch"] = "LinearLR warm-up" if warm else "none (the optimiser's lr)"
        base["note"] = f"lr {lr:g}" + (
            f", after a linear warm-up from {lr / (warm + 1):g}" if warm else ""
        )
    elif name == "cosine":
        base["torch"] = "SequentialLR(LinearLR, CosineAnnealingLR)" if warm else "CosineAnnealingLR"
        base["final_lr"] = COSINE_FLOOR * lr
        base["note"] = f"linear warm-up to {lr:g}, cosine decay to {COSINE_FLOOR * lr:g}"
    else:
        base["torch"] = "OneCycleLR(anneal_strategy='linear', cycle_momentum=True)"
        base["initial_lr"] = lr / ONECYCLE_DIV
        base["final_lr"] = lr / (ONECYCLE_DIV * ONECYCLE_FINAL_DIV)
        base["note"] = (
            f"linear from {lr / ONECYCLE_DIV:g} to {lr:g} over the warm-up, then linear to "
            f"{lr / (ONECYCLE_DIV * ONECYCLE_FINAL_DIV):g}; Adam beta1 0.95 -> 0.85 -> 0.95"
        )
    return base
