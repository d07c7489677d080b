"""The typed parameters of extract-graphs and smooth-forces, checked once when they are made."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from edopipe.errors import UsageError, choice
from edopipe.sim.sensors import (
    GraphSource,
    SensorModel,
    check_seed,
)
from edopipe.sim.sensors import sensor_model as build_sensor_model


@dataclass(frozen=True)
class ExtractParams:
    """Parameters of extract-graphs."""

    rows: int = 8
    cols: int = 8
    # Real clouds: gripper frames in the world frame, and the jaw geometry when known. None: the
    # episode's sensor configuration (from ingest), else world, gripper_a and gripper_b.
    world_frame: str | None = None
    gripper_a_frame: str | None = field(
        default=None, metadata={"help": "Gripper A's frame; default: the episode's sensor config."}
    )
    gripper_b_frame: str | None = field(
        default=None, metadata={"help": "Gripper B's frame; default: the episode's sensor config."}
    )
    jaw_width: float | None = None  # m; default: the episode's sensor configuration
    slab: float | None = None  # m, slab thickness; default half the column spacing
    min_points: int = 20  # points a slab needs for a valid curve
    degree: int = 5
    # Simulated episodes: the graph from the mesh ("mesh", exact) or from the simulated depth
    # camera ("camera") of the sensor model "none" (exact) or "rig", some of its figures
    # overridden by name in `camera`; its draws are seeded by `seed` (edopipe.sim.sensors).
    graph_source: str = "mesh"
    sensor_model: str = "none"
    camera: dict[str, Any] | None = field(
        default=None,
        metadata={"help": "Figures of the camera overridden by name (a table; sim.sensors)."},
    )
    seed: int = field(default=0, metadata={"help": "Seed of the simulated camera's draws."})

    def __post_init__(self) -> None:
        _choice_of(self.graph_source, GraphSource, "graph source")
        object.__setattr__(self, "camera", _plain(self.camera, "camera"))
        check_seed(self.seed)
        self.sensors()  # every figure checked here, once, before anything runs

    def sensors(self) -> SensorModel:
        """The sensor model these parameters name."""
        return build_sensor_model(self.sensor_model, camera=self.camera)


@dataclass(frozen=True)
class SmoothParams:
    """Parameters of smooth-forces."""

    window: int = 21
    order: int = 3
    rate_hz: float | None = field(
        default=None, metadata={"help": "Resample to this rate [Hz]; default: the median rate."}
    )
    short: str = "error"  # or "shrink"
    pair_tolerance_ms: float = 20.0
    # The F/T sensors' noise and bias of the sensor model "none" (exact) or "rig", some of its
    # figures overridden by name in `force_noise`, added before smoothing; seeded by `seed`.
    sensor_model: str = "none"
    force_noise: dict[str, Any] | None = field(
        default=None,
        metadata={"help": "Figures of the F/T noise overridden by name (a table; sim.sensors)."},
    )
    seed: int = field(default=0, metadata={"help": "Seed of the simulated F/T noise."})

    def __post_init__(self) -> None:
        object.__setattr__(self, "force_noise", _plain(self.force_noise, "force_noise"))
        check_seed(self.seed)
        self.sensors()

    def sensors(self) -> SensorModel:
        """The sensor model these parameters name."""
        return build_sensor_model(self.sensor_model, force_noise=self.force_noise)


def _choice_of(value: Any, kind: type[Enum], what: str) -> str:
    """``value`` when it names a member of ``kind``; else a UsageError listing them."""
    return choice(value, [str(m.value) for m in kind], what, error=UsageError)


def _plain(overrides: Mapping[str, Any] | None, what: str) -> dict[str, Any] | None:
    """Sensor overrides as plain JSON data (tuples as lists), as the lineage will hold them."""
    if overrides is None:
        return None
    if not isinstance(overrides, Mapping):
        raise UsageError(
            f"The sensor overrides {what} must be a table of name = value, not {overrides!r}."
        )
    return {str(k): list(v) if isinstance(v, tuple) else v for k, v in overrides.items()}
