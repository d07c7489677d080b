"""Actions of real recordings: from a command topic, or derived from the grippers or a wrench.

Whatever the source, the result is an :class:`~edopipe.core.series.ActionSeries` on ``/action``,
the channel and ``edopipe.Action`` schema that simulated episodes use, at the recorded times:

* **command topic**: one action per message, the value at a dotted ``field`` path of the
  message (``data``, ``wrench.force.z``, ``point.z``, ``pose.position.z``); the header stamp
  where the message has a header, else the log time;
* **tf**: ``separation`` is the distance between the two gripper frames minus its first value
  [m]; ``height`` is the rise of their mean height in the world frame [m]; at every stamp of
  the transforms that locate them;
* **wrench**: the measured ``force.x`` ... ``torque.z`` of one sensor, at its samples.

Levels: consecutive samples with the same value form one level (a commanded staircase holds each
value for many messages); every change of value starts the next level. A continuous action (a
derived one, a ramp) has one level per sample. Export pairs each graph with the action in force
at its time and picks its datapoints over these levels (see ``data/README.md``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edopipe.core.frames import TransformTree
from edopipe.core.rig import ActionFrom, ActionSpec, SensorConfig, TfMeasure, Unit
from edopipe.core.series import ActionSeries, WrenchSeries
from edopipe.errors import InputError
from edopipe.ingest.base import check_times

__all__ = [
    "ACTION_TYPES",
    "action_series",
    "check_coverage",
    "derive_action",
    "field_value",
]

ACTION_TYPES = frozenset(
    {f"std_msgs/msg/{t}" for t in ("Float32", "Float64")}
    | {f"std_msgs/msg/{s}Int{n}" for s in ("", "U") for n in (8, 16, 32, 64)}
    | {
        f"geometry_msgs/msg/{t}"
        for t in (
            "Wrench",
            "WrenchStamped",
            "Vector3",
            "Vector3Stamped",
            "Point",
            "PointStamped",
            "Pose",
            "PoseStamped",
        )
    }
)
"""Message types a command topic may carry (ROS 1 and ROS 2 alike; rosbags names both so)."""


def numeric_fields(msg: Any, prefix: str = "", depth: int = 0) -> list[str]:
    """The dotted paths of a message's numeric fields (header stamps left out), for messages."""
    out: list[str] = []
    for name in getattr(msg, "__dataclass_fields__", {}):
        if name in ("header", "__msgtype__"):
            continue
        value = getattr(msg, name)
        path = f"{prefix}{name}"
        if isinstance(value, int | float) and not isinstance(value, bool):
            out.append(path)
        elif depth < 4 and hasattr(value, "__dataclass_fields__"):
            out.extend(numeric_fields(value, path + ".", depth + 1))
    return out


def field_value(msg: Any, path: str, where: str) -> float:
    """The number at the dotted ``path`` of ``msg``; InputError when it has no such number."""
    value = msg
    for part in path.split("."):
        if not hasattr(value, "__dataclass_fields__") or part not in value.__dataclass_fields__:
            fields = ", ".join(numeric_fields(msg)) or "none"
            raise InputError(
                f"{where}: the message has no field {path!r}; its numeric fields are: {fields}. "
                "Name one of them as the action's field."
            )
        value = getattr(value, part)
    if isinstance(value, bool) or not isinstance(value, int | float | np.number):
        raise InputError(
            f"{where}: the field {path!r} holds "
            f"{getattr(value, '__msgtype__', type(value).__name__)}, not a number; name a "
            "numeric field as the action's field."
        )
    return float(value)


def _levels(value: NDArray[np.float64]) -> NDArray[np.int64]:
    if not len(value):
        return np.zeros(0, np.int64)
    change = np.concatenate([[0], (np.diff(value) != 0).astype(np.int64)])
    return np.cumsum(change)


def action_series(
    t_ns: Sequence[int] | NDArray[np.int64],
    value: Sequence[float] | NDArray[np.float64],
    unit: Unit,
    where: str,
) -> ActionSeries:
    """Check a recorded action stream and number its levels; InputError names the bad sample."""
    t = np.asarray(t_ns, np.int64)
    v = np.asarray(value, np.float64)
    if not len(t):
        raise InputError(
            f"{where}: there is no action sample; the action topic or the data it is derived "
            "from holds no messages. Record it, or name another action source."
        )
    bad = np.flatnonzero(~np.isfinite(v))
    if len(bad):
        i = int(bad[0])
        raise InputError(
            f"{where}: the action is {v[i]} at t = {int(t[i])} ns ({len(bad)} such sample(s)); "
            "actions must be finite numbers. Fix the recording or drop those messages."
        )
    if t[0] < 0:
        raise InputError(f"{where}: the action stamps are negative; fix the recording's stamps.")
    check_times(t, f"{where} (action)")
    index = _levels(v)
    return ActionSeries(
        kind=unit.kind,
        t_ns=t,
        value=v,
        index=index,
        levels=int(index[-1]) + 1,
        max_value=float(np.abs(v).max()),
    )


def derive_action(
    spec: ActionSpec,
    transforms: Sequence[Any],
    wrenches: Mapping[str, WrenchSeries],
    sensor: SensorConfig,
    unit: Unit,
    where: str,
) -> ActionSeries:
    """The action a tf or wrench spec derives from the recorded series."""
    if spec.source is ActionFrom.WRENCH:
        assert spec.sensor is not None and spec.field is not None
        w = wrenches.get(spec.sensor)
        if w is None:
            raise InputError(
                f"{where}: the action is derived from the wrench of sensor {spec.sensor!r}, but "
                f"the recording has the sensor(s) {', '.join(sorted(wrenches)) or 'none'}; name "
                "one of those."
            )
        group, _, ax = spec.field.partition(".")
        values = (w.force if group == "force" else w.torque)[:, "xyz".index(ax)]
        return action_series(w.t_ns, values, unit, f"{where} wrench {spec.sensor} {spec.field}")
    assert spec.source is ActionFrom.TF and spec.measure is not None
    tree = TransformTree(transforms)
    world, (ga, gb) = sensor.world, sensor.grippers
    for frame in (ga, gb):
        if not tree.connected(world, frame):
            raise InputError(
                f"{where}: the action is derived from the gripper transforms, but no chain of "
                f"transforms links the world frame {world!r} to the gripper frame {frame!r}; the "
                f"recording's frames are: {tree.listing()}. Name the frames with sensor."
                "world_frame, sensor.gripper_a_frame and sensor.gripper_b_frame."
            )
    t = np.union1d(tree.times(world, ga), tree.times(world, gb))
    start = max(int(tree.times(world, ga)[0]), int(tree.times(world, gb)[0]))
    t = t[t >= start]
    pa = np.array([tree.pose(world, ga, int(x))[0] for x in t]).reshape(-1, 3)
    pb = np.array([tree.pose(world, gb, int(x))[0] for x in t]).reshape(-1, 3)
    if spec.measure is TfMeasure.SEPARATION:
        d = np.linalg.norm(pa - pb, axis=1)
    else:
        d = 0.5 * (pa[:, 2] + pb[:, 2])
    return action_series(t, d - d[0], unit, f"{where} tf {spec.measure.value}")


def check_coverage(
    actions: ActionSeries,
    cloud_t_ns: NDArray[np.int64],
    tolerance_ms: float,
    where: str,
) -> None:
    """Raise when the action stream ends before the clouds do (beyond the tolerance)."""
    if not len(cloud_t_ns):
        return
    last_cloud, last_action = int(cloud_t_ns[-1]), int(actions.t_ns[-1])
    if last_cloud - last_action > tolerance_ms * 1e6:
        late = int((cloud_t_ns > last_action + tolerance_ms * 1e6).sum())
        raise InputError(
            f"{where}: the action stream ends at t = {last_action} ns, "
            f"{(last_cloud - last_action) / 1e6:.0f} ms before the last cloud (t = {last_cloud} "
            f"ns); {late} cloud(s) have no action in force within the tolerance of "
            f"{tolerance_ms:g} ms. Record the command until the end, or raise the action "
            "tolerance (--action-tolerance-ms) if the command is only sent when it changes."
        )
