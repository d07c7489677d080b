"""Configuration of the EDO-Net models: the variant switch and the sizes of every module."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from enum import Enum
from typing import Any

from edopipe.errors import ConfigError, EdopipeError, UsageError, choice


class Variant(Enum):
    """Which model of the paper (Section VI) one implementation is switched to."""

    EDO = "EDO"  # EDO-Net: z from the adaptation module f_φ over T observations
    NC = "NC"  # non-conditioned: no z at all
    EDO1 = "EDO1"  # EDO-Net with a single exploratory observation (T = 1)
    OF = "OF"  # oracle forward model: z encoded from the ground-truth parameters
    OS = "OS"  # oracle supervised: EDO-Net plus a head z -> parameters for an auxiliary loss
    OI = "OI"  # oracle inverse model: conditioned on the ground-truth parameters

    @property
    def uses_observations(self) -> bool:
        """Whether z comes from the adaptation module over exploratory observations."""
        return self in (Variant.EDO, Variant.EDO1, Variant.OS)

    @property
    def uses_params(self) -> bool:
        """Whether the model is conditioned on the ground-truth physical parameters."""
        return self in (Variant.OF, Variant.OI)

    @property
    def conditioned(self) -> bool:
        """Whether the model has a condition (z or parameters) at all."""
        return self is not Variant.NC

    @property
    def paper_name(self) -> str:
        """The paper's name of the variant: EDO-Net for EDO, the others as they are."""
        return "EDO-Net" if self is Variant.EDO else self.value

    @classmethod
    def parse(
        cls, name: object, where: str = "", error: type[EdopipeError] = UsageError
    ) -> Variant:
        """The variant ``name`` names, by its value or its paper name in any case (``edo``,
        ``EDO``, ``EDO-Net``); else ``error`` listing the names, with a did-you-mean."""
        if isinstance(name, Variant):
            return name
        by_name = {n.lower(): v for v in cls for n in (v.value, v.paper_name)}
        found = by_name.get(str(name).lower()) if isinstance(name, str) else None
        if found is not None:
            return found
        choice(name, VARIANT_NAMES, "model variant", where, error)
        raise AssertionError("unreachable")  # choice raised


VARIANT_NAMES = tuple(n for v in Variant for n in dict.fromkeys((v.value, v.paper_name)))
"""Every name a variant is accepted by (its value and, where it differs, its paper name)."""
FORWARD_VARIANTS = (Variant.EDO, Variant.NC, Variant.EDO1, Variant.OF, Variant.OS)
INVERSE_VARIANTS = (Variant.EDO, Variant.NC, Variant.EDO1, Variant.OS, Variant.OI)


class Connectivity(Enum):
    """Which grid nodes are 1st-order neighbours; 2nd order is always 'exactly two hops'."""

    FOUR = 4  # up/down/left/right, the ClothGraph GRID topology
    EIGHT = 8  # plus the diagonals


class ObservationScale(Enum):
    """How the adaptation module f_φ sees the positions of the observed graphs."""

    GLOBAL = "global"  # the export's per-axis normalisation, as every graph (the paper's inputs)
    # then each node's own mean and std over the train split's observations: what tells one
    # cloth from another is a few mm at a node, a small fraction of the per-axis spread
    PER_NODE = "per-node"


@dataclass(frozen=True)
class ModelConfig:
    """Sizes and switches of EDO-Net, its baselines and the inverse model (paper Sec. V-B)."""

    variant: Variant = Variant.EDO
    rows: int = 8
    cols: int = 8
    force_dim: int = 12  # per observation: the paired wrench of the two grippers, e.g. 2 x 6
    param_dim: int = 2  # ground-truth parameters (stiffness, bending) for OF, OS and OI
    action_dim: int = 1
    hidden: int = 32  # hidden size of every MLP and of the node/edge embeddings
    p: int = 32  # size of z and of the RNN hidden state
    M: int = 4  # message-passing steps
    connectivity: Connectivity = Connectivity.FOUR
    residual: bool = True  # h_m = h_(m-1) + Φ(...) as in the cited propagation networks
    # f_φ's inputs: the observed graphs' scale, and whether it reads the observed wrenches
    # (the paper's O_t = (G_t, F_t)) or the graphs alone
    explore_scale: ObservationScale = ObservationScale.GLOBAL
    explore_forces: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.variant, Variant):
            raise ConfigError(f"The model variant must be a Variant, not {self.variant!r}.")
        if not isinstance(self.connectivity, Connectivity):
            raise ConfigError(
                f"The grid connectivity must be a Connectivity, not {self.connectivity!r}."
            )
        if not isinstance(self.explore_scale, ObservationScale):
            raise ConfigError(
                f"The observation scale must be an ObservationScale, not {self.explore_scale!r}."
            )
        for switch in ("residual", "explore_forces"):
            if not isinstance(getattr(self, switch), bool):
                raise ConfigError(
                    f"The model switch {switch} must be true or false, not "
                    f"{getattr(self, switch)!r}."
                )
        for name in ("rows", "cols"):
            if not _is_int(getattr(self, name)) or getattr(self, name) < 2:
                raise ConfigError(f"The grid needs at least 2 {name}, got {getattr(self, name)!r}.")
        for name in ("force_dim", "param_dim", "action_dim", "hidden", "p", "M"):
            value = getattr(self, name)
            if not _is_int(value) or value < 1:
                raise ConfigError(
                    f"The model size {name} must be a positive integer, not {value!r}."
                )

    @property
    def nodes(self) -> int:
        """Number of graph nodes, rows * cols."""
        return self.rows * self.cols

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready data (enums as their values), for checkpoints and model cards."""
        out = asdict(self)
        out["variant"] = self.variant.value
        out["connectivity"] = self.connectivity.value
        out["explore_scale"] = self.explore_scale.value
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`; unknown keys or values raise ConfigError."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"Unknown model config keys: {', '.join(unknown)}.")
        kw = dict(data)
        try:
            if "variant" in kw:
                kw["variant"] = Variant(kw["variant"])
            if "connectivity" in kw:
                kw["connectivity"] = Connectivity(kw["connectivity"])
            if "explore_scale" in kw:
                kw["explore_scale"] = ObservationScale(kw["explore_scale"])
        except ValueError as exc:
            raise ConfigError(f"Invalid model config value: {exc}.") from None
        return cls(**kw)


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)
