"""The hyperparameters of a training run, declared once with their defaults and help, and the
observation rules they name. Free of torch, so that the command line and the stage checks
read them without loading it."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from edopipe.core.choices import Schedule
from edopipe.core.params import default, help_line, names
from edopipe.errors import UsageError, choice
from edopipe.model.config import ObservationScale

DEFAULT_T = 5  # the paper's tables use T = 5


class ObservationRule(StrEnum):
    """Which T of the L recorded exploratory observations (evenly spaced over the pull) a model
    reads; EDO1 is the same rule at T = 1."""

    FIRST = "first"  # O_1 .. O_T, the paper's text: the start of the pull (T = 1: at rest)
    EVEN_END = "even-end"  # evenly spaced, ending at the last one (T = 1: fully pulled)
    EVEN = "even"  # evenly spaced over the whole pull, both ends included (T = 1: at rest)


class TSampling(StrEnum):
    """How many observations a training batch reads: always T, or a fresh T per batch."""

    FIXED = "fixed"  # every batch, epoch and evaluation at T
    UNIFORM = "uniform"  # each training batch draws T uniformly on 1 .. T_max (seeded)


# The observation rule and T sampling: the paper's O_1 .. O_T at a fixed T. With f_φ reading
# the graphs alone, the ablation on sim-paper-subset's val split (benchmarks/README.md,
# ablation_observations) found no other rule, and no T drawn per batch, better by more than 1 %,
# and none that made the probe of z improve with T; so the paper's text is kept.
EXPLORE_SAMPLING = ObservationRule.FIRST


DEFAULT_T_SAMPLING = TSampling.FIXED


# f_φ's inputs, chosen by the ablation on sim-paper-subset's val split
# (benchmarks/ablation_observations.py with EDOPIPE_ABLATION_STUDY=inputs, README "Departures
# from the paper"): the graphs alone, at the export's per-axis scale. Through the rig's F/T
# sensors most wrench channels are mostly the recording's bias (about the channel's whole
# spread over the grid), a code unique to each cloth that f_φ learns instead of the cloth's
# properties; per-node scaling changed the val error by under 1 %, so the simpler scale stays.
DEFAULT_EXPLORE_SCALE = ObservationScale.GLOBAL.value
DEFAULT_EXPLORE_FORCES = False


@dataclass(frozen=True)
class TrainParams:
    """The hyperparameters of a training run, declared once, with their defaults.

    The keywords of :func:`edopipe.train.train`, the keys of the train stage (besides how it
    runs: ``device``, ``threads``, ``workers``, ``executor``) and the options of
    ``edopipe train`` take their names and defaults from here; a test checks that the three
    agree (tests/train/test_params.py). ``help`` in each field's metadata is the one line that
    describes it. :class:`TrainConfig` is the resolved, checked record of one run.
    """

    T: int | None = field(
        default=None, metadata={"help": f"Exploratory observations (default {DEFAULT_T})."}
    )
    epochs: int = field(default=100, metadata={"help": "Epochs (the paper uses 5000)."})
    batch_size: int = field(default=8, metadata={"help": "Batch size."})
    lr: float = field(default=1e-3, metadata={"help": "Adam learning rate."})
    weight_decay: float = field(default=1e-5, metadata={"help": "Adam weight decay."})
    schedule: Schedule | str = field(
        default=Schedule.CONSTANT.value,
        metadata={"help": "lr schedule: constant, cosine or onecycle."},
    )
    warmup_epochs: int | None = field(
        default=None,
        metadata={"help": "Linear lr warm-up epochs (default: 0, 5 % or 30 % of the epochs)."},
    )
    seed: int = field(default=0, metadata={"help": "Seed of the initialisation and batches."})
    inverse: bool = field(default=False, metadata={"help": "Train the inverse dynamics model."})
    os_weight: float = field(
        default=1.0, metadata={"help": "Weight of OS's supervised loss on the parameters."}
    )
    explore_sampling: ObservationRule | str = field(
        default=EXPLORE_SAMPLING.value,
        metadata={"help": "Which recorded observations: first, even-end or even."},
    )
    T_sampling: TSampling | str = field(
        default=DEFAULT_T_SAMPLING.value,
        metadata={"help": "fixed: T in every batch; uniform: T drawn per batch on 1..T_max."},
    )
    T_max: int | None = field(
        default=None,
        metadata={"help": "Largest T a uniform draw gives (default: every recorded one)."},
    )
    explore_scale: ObservationScale | str = field(
        default=DEFAULT_EXPLORE_SCALE,
        metadata={"help": "How f_φ scales observed graphs: global (as every graph) or per-node."},
    )
    explore_forces: bool = field(
        default=DEFAULT_EXPLORE_FORCES,
        metadata={"help": "Whether f_φ reads the observed wrenches besides the graphs."},
    )


TRAIN_PARAMS = names(TrainParams)
"""The names of the training hyperparameters, in their declared order."""


def hyperparameters(values: Mapping[str, Any]) -> dict[str, Any]:
    """The training hyperparameters among ``values`` (keyword arguments, or the options of
    ``edopipe train``, whose names are the lower-case ones: ``t`` for ``T``), by their names."""
    return {name: values[name if name in values else name.lower()] for name in TRAIN_PARAMS}


def train_default(name: str) -> Any:
    """The default of the training hyperparameter ``name``."""
    return default(TrainParams, name)


def train_help(name: str) -> str:
    """The one-line description of the training hyperparameter ``name``."""
    return help_line(TrainParams, name)


def exploration_indices(
    length: int, T: int, rule: ObservationRule | str = EXPLORE_SAMPLING
) -> list[int]:
    """Indices of T of ``length`` recorded observations, ascending, chosen by ``rule``."""
    if not 1 <= T <= length:
        raise UsageError(f"T must be between 1 and the recorded {length} observations, not {T}.")
    rule = parse_rule(rule)
    if rule is ObservationRule.FIRST:
        return list(range(T))
    if rule is ObservationRule.EVEN_END:
        return [((k + 1) * length + T - 1) // T - 1 for k in range(T)]
    if T == 1:
        return [0]
    # round(k (L - 1) / (T - 1)) in integers; the step is at least 1, so the indices are distinct.
    return [(2 * k * (length - 1) + T - 1) // (2 * (T - 1)) for k in range(T)]


def parse_rule(rule: ObservationRule | str) -> ObservationRule:
    """An observation rule from its name; UsageError naming the rules otherwise."""
    return ObservationRule(
        choice(str(rule), list(ObservationRule), "explore_sampling", error=UsageError)
    )


def parse_t_sampling(value: TSampling | str) -> TSampling:
    """A T sampling from its name; UsageError naming the choices otherwise."""
    return TSampling(choice(str(value), list(TSampling), "T_sampling", error=UsageError))
