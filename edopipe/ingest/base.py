"""What every ingest converter shares: options, the report, and checks on incoming series."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from edopipe.core.rig import DEFAULT_ACTION_TOLERANCE_MS, ActionSpec, SensorConfig
from edopipe.errors import ConfigError, InputError
from edopipe.io.mcapfile import DEFAULT_LIMITS, Limits
from edopipe.io.salvage import Loss


class SourceKind(StrEnum):
    """The kinds of recording `edopipe ingest` accepts."""

    ROS2_BAG = "ros2-bag"  # rosbag2 folder, mcap or sqlite3 storage
    ROS1_BAG = "ros1-bag"  # ROS 1 .bag file
    ROS2_MCAP = "ros2-mcap"  # a ROS 2 bag's .mcap without its metadata.yaml
    EPISODE = "episode"  # an edopipe episode, re-validated and copied
    CLOUD_FOLDER = "cloud-folder"  # PLY/PCD clouds plus a wrench CSV


@dataclass(frozen=True)
class IngestOptions:
    """How to read one recording. Topic names given here win over discovery by message type.

    The fields a pipeline's ingest stage may set are its keys, besides ``manifest`` and how it
    runs; the rest (``"pipeline": False`` in their metadata) are the
    library's. :meth:`from_params` reads them from a pipeline file's plain values."""

    cloud_topic: str | None = None
    wrench_topics: Mapping[str, str] = field(
        default_factory=dict,
        metadata={"help": 'Wrench topic -> sensor id ({ "/ft_left/wrench" = "a" }); {}: found.'},
    )
    tf_topics: tuple[str, ...] = field(default=("/tf", "/tf_static"), metadata={"pipeline": False})
    # Frame the grippers' transforms are expressed in (the robot's world frame).
    world_frame: str | None = None
    salvage: bool = False
    limits: Limits = field(default=DEFAULT_LIMITS, metadata={"pipeline": False})
    action: ActionSpec | None = field(
        default=None,
        metadata={"help": "Where every recording's action comes from (wins over the manifest)."},
    )
    sensor: SensorConfig = field(
        default_factory=SensorConfig,
        metadata={"help": "The rig's frames and jaw (a table; each key wins over the manifest)."},
    )
    action_tolerance_ms: float = DEFAULT_ACTION_TOLERANCE_MS

    @classmethod
    def from_params(cls, raw: Mapping[str, Any], where: str) -> IngestOptions:
        """The options a pipeline's ingest stage gives (plain TOML values, only the keys of
        the fields a pipeline sets); ConfigError starting with ``where`` for a bad value."""
        for key in ("world_frame", "cloud_topic"):
            if raw.get(key) is not None and not isinstance(raw[key], str):
                raise ConfigError(f"{where}: `{key}` must be a string, not {raw[key]!r}.")
        topics = raw.get("wrench_topics", {})
        if not isinstance(topics, Mapping) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in topics.items()
        ):
            raise ConfigError(
                f"{where}: `wrench_topics` must map each wrench topic to its sensor id, e.g. "
                f'{{ "/ft_a/wrench" = "a" }}, not {topics!r}.'
            )
        tolerance = raw.get("action_tolerance_ms", DEFAULT_ACTION_TOLERANCE_MS)
        if isinstance(tolerance, bool) or not isinstance(tolerance, int | float) or tolerance <= 0:
            raise ConfigError(
                f"{where}: `action_tolerance_ms` must be a number above 0, not {tolerance!r}."
            )
        return cls(
            cloud_topic=raw.get("cloud_topic"),
            wrench_topics=dict(topics),
            world_frame=raw.get("world_frame"),
            salvage=bool(raw.get("salvage", False)),
            action=ActionSpec.parse(raw["action"], where) if "action" in raw else None,
            sensor=SensorConfig.parse(raw.get("sensor", {}), where),
            action_tolerance_ms=float(tolerance),
        )


@dataclass
class ConvertReport:
    """What a converter read; becomes part of the episode's sensor configuration."""

    kind: SourceKind
    topics: dict[str, str] = field(default_factory=dict)  # role -> input topic or file
    messages: int = 0
    clouds: int = 0
    dropped_points: int = 0  # NaN/inf points removed from clouds (is_dense=false)
    losses: list[Loss] = field(default_factory=list)  # salvage only
    notes: list[str] = field(default_factory=list)
    # What the user should act on (a missing frame, no action); printed, and kept in notes.
    warnings: list[str] = field(default_factory=list)

    def as_config(self) -> dict[str, Any]:
        """The report as plain data for the episode metadata's config."""
        return {
            "kind": self.kind.value,
            "topics": dict(sorted(self.topics.items())),
            "messages": self.messages,
            "clouds": self.clouds,
            "dropped_points": self.dropped_points,
            "salvaged_losses": [loss.describe() for loss in self.losses],
            "notes": list(self.notes),
            "warnings": list(self.warnings),
        }


class Sink(Protocol):
    """Where a converter puts what it reads (an EpisodeWriter)."""

    def add_cloud(self, cloud: Any, topic: str = ...) -> None: ...
    def add_wrench(self, series: Any, topic: str | None = ...) -> None: ...
    def add_transforms(self, series: Any, topic: str = ...) -> None: ...
    def add_actions(self, series: Any, topic: str = ...) -> None: ...


class Converter(Protocol):
    """Signature of a converter: read ``source`` into ``sink``, return what it did."""

    def __call__(self, source: Path, sink: Sink, options: IngestOptions) -> ConvertReport: ...


def check_times(t_ns: NDArray[np.int64], where: str) -> None:
    """Raise InputError when timestamps are not strictly increasing, naming the first bad one."""
    t = np.asarray(t_ns, np.int64)
    if len(t) < 2:
        return
    bad = np.flatnonzero(np.diff(t) <= 0)
    if len(bad):
        i = int(bad[0])
        kind = "duplicated" if t[i + 1] == t[i] else "going backwards"
        raise InputError(
            f"{where}: timestamps are {kind} at sample {i + 1} (t = {int(t[i + 1])} ns after "
            f"{int(t[i])} ns); {len(bad)} such sample(s). Fix the recording's header stamps."
        )


def check_finite(values: NDArray[np.float64], t_ns: NDArray[np.int64], where: str) -> None:
    """Raise InputError when a wrench holds NaN or inf, naming the first time it does."""
    bad = ~np.isfinite(values).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(
            f"{where}: the wrench holds NaN or inf at t = {int(t_ns[i])} ns "
            f"({int(bad.sum())} sample(s)); fix or drop those samples before ingesting."
        )


@dataclass(frozen=True)
class SampleInfo:
    """Who a recording is: from flags or a sidecar manifest."""

    sample_id: str
    environment: str = "bandage"
    physical: Mapping[str, float] = field(default_factory=dict)
    textile: Mapping[str, str] = field(default_factory=dict)
    # Sensor configuration: jaw width and axis, world, cloud and gripper frames.
    sensor: SensorConfig = field(default_factory=SensorConfig)
    action: ActionSpec | None = None  # where the action comes from; None: no action
