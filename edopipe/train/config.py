"""A training run's configuration: the variant, the paper's recipe and what checks it.

:class:`TrainConfig` is everything that determines a run; it is stored as JSON in every
checkpoint and in ``run.json``. The helpers here name a variant (:func:`display_name`), pick the
exploratory observations (:func:`exploration_indices`, by an :class:`ObservationRule`; with
:class:`TSampling` a run draws T afresh for every batch) and the device (:func:`resolve_device`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import torch

from edopipe.errors import ConfigError, UsageError
from edopipe.io.jsonio import jsonable
from edopipe.model import ModelConfig, Variant
from edopipe.train.groundtruth import needs_ground_truth
from edopipe.train.params import (
    EXPLORE_SAMPLING,
    ObservationRule,
    TSampling,
    parse_rule,
    parse_t_sampling,
    train_default,
)
from edopipe.train.schedule import check_schedule, check_warmup

__all__ = [
    "EVAL_CHUNK",
    "TRAIN_CODE_VERSION",
    "TrainConfig",
    "display_name",
    "parse_variant",
    "resolve_device",
]

TRAIN_CODE_VERSION = "3"


EVAL_CHUNK = 2048


def display_name(variant: Variant | str) -> str:
    """The paper's name of a variant: EDO -> EDO-Net, the others as they are."""
    return Variant.parse(variant).paper_name


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """``auto`` -> CUDA when present, else the CPU; otherwise the named device, checked."""
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except RuntimeError as err:
        raise UsageError(f"Unknown device {device!r}; use auto, cpu or cuda[:N].") from err
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise UsageError(f"Device {device!r} was asked for, but CUDA is not available here.")
    return dev


def parse_variant(variant: Variant | str) -> Variant:
    """A variant from its name in any case; UsageError naming the variants otherwise."""
    return Variant.parse(variant)


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a training run (stored as JSON in checkpoints and run.json):
    the resolved and checked :class:`~edopipe.train.params.TrainParams` of one run, with its
    variant, environment and model."""

    variant: Variant
    env: str | None
    T: int
    epochs: int
    batch_size: int = train_default("batch_size")
    lr: float = train_default("lr")
    weight_decay: float = train_default("weight_decay")
    schedule: str = train_default("schedule")  # constant | cosine | onecycle
    warmup_epochs: int = 0  # resolved: TrainParams' None becomes the schedule's own share
    seed: int = train_default("seed")
    inverse: bool = train_default("inverse")
    freeze_adaptation: bool = False
    os_weight: float = train_default("os_weight")
    normalised: bool = True
    explore_sampling: ObservationRule = EXPLORE_SAMPLING
    T_sampling: TSampling = TSampling.FIXED  # a drawn T needs T_max, which a run resolves
    T_max: int | None = None  # the largest T a uniform draw gives; None with a fixed T
    init_from: Mapping[str, Any] | None = None  # run_id, name, variant, env, dataset_version
    model: ModelConfig = field(default_factory=ModelConfig)

    def __post_init__(self) -> None:
        checks = (
            ("epochs", self.epochs, 1),
            ("batch_size", self.batch_size, 1),
            ("T", self.T, 1),
        )
        for name, value, low in checks:
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise UsageError(f"{name} must be an integer of at least {low}, not {value!r}.")
        if not math.isfinite(self.lr) or self.lr <= 0:
            raise UsageError(f"lr must be a finite positive number, not {self.lr!r}.")
        if not math.isfinite(self.weight_decay) or self.weight_decay < 0:
            raise UsageError(
                f"weight_decay must be finite and non-negative, not {self.weight_decay!r}."
            )
        if not math.isfinite(self.os_weight) or self.os_weight < 0:
            raise UsageError(f"os_weight must be finite and non-negative, not {self.os_weight!r}.")
        check_warmup(check_schedule(self.schedule), self.warmup_epochs, self.epochs)
        object.__setattr__(self, "explore_sampling", parse_rule(self.explore_sampling))
        object.__setattr__(self, "T_sampling", parse_t_sampling(self.T_sampling))
        if self.T_sampling is TSampling.UNIFORM:
            t_max = self.T_max
            if not isinstance(t_max, int) or isinstance(t_max, bool) or t_max < self.T:
                raise UsageError(
                    f"T_max must be an integer of at least T = {self.T} when T is drawn per "
                    f"batch (T_sampling = uniform), not {t_max!r}."
                )
        elif self.T_max is not None:
            raise UsageError(
                f"T_max = {self.T_max!r} is only read when T is drawn per batch; set "
                "T_sampling = uniform, or leave T_max out."
            )
        if self.model.variant is not self.variant:
            raise UsageError(
                f"The model config is switched to {self.model.variant.value}, but the run to "
                f"{self.variant.value}; they must agree."
            )

    @property
    def uses_observations(self) -> bool:
        """Whether the model reads the exploratory observations."""
        return self.variant.uses_observations

    @property
    def drawn_T(self) -> range | None:
        """The T values a training batch may draw (1 .. T_max), None with a fixed T."""
        if self.T_sampling is TSampling.UNIFORM and self.T_max is not None:
            return range(1, self.T_max + 1)
        return None

    @property
    def uses_params(self) -> bool:
        """Whether the model or its loss reads the ground-truth parameters."""
        return needs_ground_truth(self.variant, self.inverse)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready data."""
        out: dict[str, Any] = {f.name: getattr(self, f.name) for f in fields(self)}
        out["variant"] = self.variant.value
        out["explore_sampling"] = self.explore_sampling.value
        out["T_sampling"] = self.T_sampling.value
        out["model"] = self.model.to_dict()
        out["init_from"] = None if self.init_from is None else dict(self.init_from)
        return jsonable(out)  # type: ignore[no-any-return]

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict`; raise ConfigError on unknown or malformed keys."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"Unknown training config keys: {', '.join(unknown)}.")
        kw = dict(data)
        try:
            kw["variant"] = Variant(kw["variant"])
            kw["model"] = ModelConfig.from_dict(kw.get("model", {}))
            return cls(**kw)
        except (KeyError, ValueError, TypeError, UsageError) as err:
            raise ConfigError(f"Malformed training config ({err}).") from err
