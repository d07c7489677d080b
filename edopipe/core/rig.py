"""The recording rig's configuration, typed and validated once: sensors and where actions come from.

A real recording says nothing about which of its frames are the grippers or what the robot
commanded; the manifest (or the ``ingest`` command line) does. This module turns those loose
keys into two frozen records, validated at the boundary and then carried in the episode
metadata (``config["sensor"]`` and ``config["action"]``) so that later stages read the same
values:

* :class:`SensorConfig`: jaw width and axis, the world, cloud and gripper frames, free-text
  camera and force/torque sensor models;
* :class:`ActionSpec`: the action of an interaction, read from a command topic
  (``{ topic = "/bandage/force_cmd", field = "data" }``) or derived from what was recorded
  (``{ from = "tf", measure = "separation" }``, ``{ from = "wrench", sensor = "a",
  field = "force.z" }``), with its unit (N or m).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from edopipe.core.records import ActionKind, Environment, check_name
from edopipe.errors import ConfigError, UnsafeNameError

__all__ = [
    "DEFAULT_ACTION_TOLERANCE_MS",
    "DEFAULT_DATAPOINTS",
    "DEFAULT_GRIPPER_FRAMES",
    "DEFAULT_WORLD_FRAME",
    "SENSOR_KEYS",
    "ActionFrom",
    "ActionSpec",
    "SensorConfig",
    "TfMeasure",
    "Unit",
    "parse_action_option",
]

DEFAULT_ACTION_TOLERANCE_MS = 250.0
"""How old the last action sample before a cloud may be to count as the action in force [ms]."""

DEFAULT_DATAPOINTS = 30
"""Datapoints per interaction recording, evenly spaced over its action levels."""

DEFAULT_WORLD_FRAME = "world"
DEFAULT_GRIPPER_FRAMES = ("gripper_a", "gripper_b")

SENSOR_KEYS: Mapping[str, str] = {
    "jaw_width": "length",
    "jaw_axis": "axis",
    "jaw_axis_local": "axis",
    "world_frame": "frame",
    "cloud_frame": "frame",
    "gripper_a_frame": "frame",
    "gripper_b_frame": "frame",
    "camera": "text",
    "ft_sensor": "text",
    "wrench_topics": "topics",
}
"""The sensor configuration keys, with the kind of value each takes."""

_FIELD_PATH = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*){0,7}$")
_WRENCH_FIELDS = tuple(f"{g}.{a}" for g in ("force", "torque") for a in "xyz")


def _fail(where: str, message: str) -> ConfigError:
    return ConfigError(f"{where}: {message}")


def number(value: Any, what: str, where: str) -> float:
    """A finite number from a TOML number or a CSV text; ConfigError otherwise."""
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            raise _fail(where, f"{what} is {value!r}, which is not a number.") from None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _fail(where, f"{what} is {value!r}; give a number.")
    out = float(value)
    if not math.isfinite(out):
        raise _fail(where, f"{what} is {value}; give a finite number or leave it out.")
    return out


def text(value: Any, what: str, where: str) -> str:
    """A text (numbers are kept as their text)."""
    if isinstance(value, bool) or not isinstance(value, str | int | float):
        raise _fail(where, f"{what} is {value!r}; give a text or a number.")
    return str(value)


def frame(value: Any, what: str, where: str) -> str:
    """A frame name: a safe name, a leading '/' dropped as tf does."""
    name = text(value, what, where).strip().lstrip("/")
    try:
        return check_name(name, what)
    except UnsafeNameError as err:
        raise UnsafeNameError(f"{where}: {err}") from err


def topics(value: Any, what: str, where: str) -> tuple[tuple[str, str], ...]:
    """The rig's wrench topics and the sensor id of each, sorted: a table ``{ "/ft_a/wrench" =
    "a" }``, or the text ``/ft_a/wrench=a,/ft_b/wrench=b`` (a CSV cell)."""
    if isinstance(value, str):
        pairs = [p.partition("=") for p in re.split(r"[\s,;]+", value.strip()) if p]
        if any(not sep for _, sep, _ in pairs):
            raise _fail(where, f"{what} is {value!r}; write TOPIC=SENSOR pairs, comma-separated.")
        value = {t: s for t, _, s in pairs}
    if not isinstance(value, Mapping) or not value:
        raise _fail(where, f'{what} is {value!r}; give a table such as {{ "/ft_a/wrench" = "a" }}.')
    out = {}
    for topic, sensor in value.items():
        if not isinstance(topic, str) or not topic.startswith("/"):
            raise _fail(where, f"{what}: the topic {topic!r} must be a name starting with '/'.")
        out[topic] = frame(sensor, f"the sensor id of {topic} in {what}", where)
    if len(set(out.values())) != len(out):
        raise _fail(where, f"{what} gives two topics the same sensor id; give each its own.")
    return tuple(sorted(out.items()))


def axis(value: Any, what: str, where: str) -> tuple[float, float, float]:
    """A direction as a unit 3-vector: ``x``, ``-y``..., or three numbers."""
    if isinstance(value, str):
        t = value.strip().lower().lstrip("+")
        sign, name = (-1.0, t[1:]) if t.startswith("-") else (1.0, t)
        if name in ("x", "y", "z"):
            vec = [0.0, 0.0, 0.0]
            vec["xyz".index(name)] = sign
            return (vec[0], vec[1], vec[2])
        value = [v for v in re.split(r"[\s,;]+", value.strip()) if v]
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise _fail(where, f"{what} is {value!r}; give x, y, z (or -x, -y, -z) or three numbers.")
    vec = [number(v, what, where) for v in value]
    norm = math.sqrt(sum(v * v for v in vec))
    if norm < 1e-9:
        raise _fail(where, f"{what} is the zero vector; give a direction.")
    return (vec[0] / norm, vec[1] / norm, vec[2] / norm)


@dataclass(frozen=True)
class SensorConfig:
    """How a rig's sensors are laid out; every field optional (None: the stage's default)."""

    jaw_width: float | None = None  # m
    jaw_axis: tuple[float, float, float] | None = None  # unit vector, world frame
    jaw_axis_local: tuple[float, float, float] | None = None  # unit vector, gripper frame
    world_frame: str | None = None
    cloud_frame: str | None = None
    gripper_a_frame: str | None = None
    gripper_b_frame: str | None = None
    camera: str | None = None
    ft_sensor: str | None = None
    # The rig's wrench topics -> sensor ids, sorted (("/ft_left/wrench", "a"), ...).
    wrench_topics: tuple[tuple[str, str], ...] | None = None

    @classmethod
    def parse(cls, raw: Mapping[str, Any], where: str) -> SensorConfig:
        """Validate loose keys (a manifest's ``sensor`` table, CLI pairs); ConfigError if bad."""
        if not isinstance(raw, Mapping):
            raise _fail(where, f"sensor must be a table of name = value, not {raw!r}.")
        values: dict[str, Any] = {}
        for name, value in raw.items():
            kind = SENSOR_KEYS.get(str(name))
            what = f"sensor.{name}"
            if kind is None:
                raise _fail(
                    where,
                    f"unknown sensor key {name!r}; the known ones are {', '.join(SENSOR_KEYS)}.",
                )
            if kind == "length":
                width = number(value, what, where)
                if width <= 0:
                    raise _fail(
                        where, f"{what} is {width}; give a length in metres greater than 0."
                    )
                values[name] = width
            elif kind == "axis":
                values[name] = axis(value, what, where)
            elif kind == "frame":
                values[name] = frame(value, f"frame name {what}", where)
            elif kind == "topics":
                values[name] = topics(value, what, where)
            else:
                values[name] = text(value, what, where)
        return cls(**values)

    @classmethod
    def from_config(cls, raw: Any, where: str) -> SensorConfig:
        """Read back what :meth:`as_config` stored in an episode (validated again)."""
        if raw is None:
            return cls()
        return cls.parse(raw, f"{where}, sensor configuration")

    def as_config(self) -> dict[str, Any]:
        """The set fields as plain data for the episode metadata (axes as lists)."""
        out: dict[str, Any] = {}
        for name in SENSOR_KEYS:
            value = getattr(self, name)
            if value is not None and SENSOR_KEYS[name] == "topics":
                out[name] = dict(value)
            elif value is not None:
                out[name] = list(value) if isinstance(value, tuple) else value
        return out

    def merged(self, over: SensorConfig) -> SensorConfig:
        """This configuration with every field that ``over`` sets replaced."""
        return SensorConfig(
            **{
                n: getattr(over, n) if getattr(over, n) is not None else getattr(self, n)
                for n in SENSOR_KEYS
            }
        )

    @property
    def world(self) -> str:
        """The world frame, or the default ``world``."""
        return self.world_frame or DEFAULT_WORLD_FRAME

    @property
    def grippers(self) -> tuple[str, str]:
        """The frames of gripper A and B, or the defaults."""
        return (
            self.gripper_a_frame or DEFAULT_GRIPPER_FRAMES[0],
            self.gripper_b_frame or DEFAULT_GRIPPER_FRAMES[1],
        )


class ActionFrom(StrEnum):
    """Where an episode's action comes from."""

    TOPIC = "topic"  # a command topic of the recording
    TF = "tf"  # derived from the gripper transforms
    WRENCH = "wrench"  # a measured force of one sensor
    SIMULATION = "simulation"  # written by the simulator


class TfMeasure(StrEnum):
    """What a tf-derived action measures."""

    SEPARATION = "separation"  # change of the distance between the grippers [m]
    HEIGHT = "height"  # rise of the grippers' mean height in the world frame [m]


class Unit(StrEnum):
    """Units an action may be given in."""

    N = "N"
    M = "m"

    @property
    def kind(self) -> ActionKind:
        """The action kind a value of this unit is."""
        return ActionKind.FORCE if self is Unit.N else ActionKind.DISPLACEMENT


_DEFAULT_UNITS = {Environment.BANDAGE: Unit.N, Environment.LIFT: Unit.M, Environment.PULL: Unit.M}
_ACTION_KEYS = {
    ActionFrom.TOPIC: ("from", "topic", "field", "unit"),
    ActionFrom.TF: ("from", "measure", "unit"),
    ActionFrom.WRENCH: ("from", "sensor", "field", "unit"),
}


@dataclass(frozen=True)
class ActionSpec:
    """Where the action of a recording comes from, and its unit."""

    source: ActionFrom
    topic: str | None = None  # TOPIC: the command topic
    field: str | None = None  # TOPIC: dotted path into the message; WRENCH: force.z, ...
    measure: TfMeasure | None = None  # TF
    sensor: str | None = None  # WRENCH: the sensor id
    unit: Unit | None = None  # None: the environment's default

    @classmethod
    def parse(cls, raw: Any, where: str) -> ActionSpec:
        """Validate a manifest's ``action`` table; ConfigError names the bad key."""
        if not isinstance(raw, Mapping):
            raise _fail(where, f'action must be a table such as {{ topic = "/cmd" }}, not {raw!r}.')
        src = raw.get("from", "topic" if "topic" in raw else None)
        try:
            source = ActionFrom(str(src))
        except ValueError:
            raise _fail(
                where,
                f"action.from is {src!r}; use tf or wrench, or give action.topic for a command "
                "topic.",
            ) from None
        if source is ActionFrom.SIMULATION:
            raise _fail(where, "action.from = 'simulation' is written by simulate only.")
        unknown = sorted(set(map(str, raw)) - set(_ACTION_KEYS[source]))
        if unknown:
            raise _fail(
                where,
                f"unknown action key(s) {', '.join(unknown)} for an action from {source.value}; "
                f"use {', '.join(_ACTION_KEYS[source])}.",
            )
        unit = None
        if "unit" in raw:
            try:
                unit = Unit(str(raw["unit"]))
            except ValueError:
                raise _fail(where, f"action.unit is {raw['unit']!r}; use N or m.") from None
        if source is ActionFrom.TOPIC:
            topic = text(raw.get("topic", ""), "action.topic", where).strip()
            if not topic.startswith("/") or any(c.isspace() for c in topic):
                raise _fail(where, f"action.topic is {topic!r}; give a topic name like /cmd.")
            fld = cls._path(raw.get("field", "data"), where)
            return cls(source, topic=topic, field=fld, unit=unit)
        if source is ActionFrom.TF:
            m = raw.get("measure", "")
            try:
                measure = TfMeasure(str(m))
            except ValueError:
                raise _fail(where, f"action.measure is {m!r}; use separation or height.") from None
            return cls(source, measure=measure, unit=unit or Unit.M)
        sensor = text(raw.get("sensor", ""), "action.sensor", where)
        try:
            check_name(sensor, "sensor id")
        except UnsafeNameError as err:
            raise UnsafeNameError(f"{where}: action.sensor: {err}") from err
        fld = str(raw.get("field", ""))
        if fld not in _WRENCH_FIELDS:
            raise _fail(where, f"action.field is {fld!r}; use one of {', '.join(_WRENCH_FIELDS)}.")
        unit = unit or (Unit.N if fld.startswith("force") else None)
        if unit is None:
            raise _fail(where, "a torque has no N or m unit; give action.unit explicitly.")
        return cls(source, sensor=sensor, field=fld, unit=unit)

    @staticmethod
    def _path(value: Any, where: str) -> str:
        path = text(value, "action.field", where).strip()
        if not _FIELD_PATH.fullmatch(path):
            raise _fail(
                where,
                f"action.field is {path!r}; give a dotted path into the message such as data, "
                "wrench.force.z or pose.position.z.",
            )
        return path

    def unit_for(self, environment: Environment | str) -> Unit:
        """The unit: the given one, else the source's (tf m, a force N), else the environment's
        (bandage N, lift m, pull m)."""
        if self.unit is not None:
            return self.unit
        if self.source is ActionFrom.TF:
            return Unit.M
        if self.source is ActionFrom.WRENCH and (self.field or "").startswith("force"):
            return Unit.N
        return _DEFAULT_UNITS[Environment(environment)]

    def describe(self) -> str:
        """One line for cards and messages: where the action came from."""
        if self.source is ActionFrom.TOPIC:
            return f"topic {self.topic} field {self.field}"
        if self.source is ActionFrom.TF:
            return f"tf {self.measure.value if self.measure else ''} of the grippers"
        if self.source is ActionFrom.WRENCH:
            return f"wrench {self.field} of sensor {self.sensor}"
        return "simulation"

    def as_config(self, environment: Environment | str) -> dict[str, Any]:
        """Plain data for the episode metadata, with the unit resolved."""
        out: dict[str, Any] = {"from": self.source.value}
        for name in ("topic", "field", "sensor"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        if self.measure is not None:
            out["measure"] = self.measure.value
        out["unit"] = self.unit_for(environment).value
        out["describe"] = self.describe()
        return out


def parse_action_option(value: str, unit: str | None = None) -> ActionSpec:
    """The ``--action-topic TOPIC[:FIELD]`` option as an ActionSpec."""
    topic, _, fld = value.partition(":")
    raw: dict[str, Any] = {"topic": topic, "field": fld or "data"}
    if unit:
        raw["unit"] = unit
    return ActionSpec.parse(raw, "--action-topic")


def parse_action_from_option(value: str, unit: str | None = None) -> ActionSpec:
    """The ``--action-from`` option: ``tf:separation``, ``tf:height`` or ``wrench:SENSOR:FIELD``."""
    parts = value.split(":")
    raw: dict[str, Any]
    if parts[0] == "tf" and len(parts) == 2:
        raw = {"from": "tf", "measure": parts[1]}
    elif parts[0] == "wrench" and len(parts) == 3:
        raw = {"from": "wrench", "sensor": parts[1], "field": parts[2]}
    else:
        raise ConfigError(
            f"--action-from {value!r}: use tf:separation, tf:height or wrench:SENSOR:force.z."
        )
    if unit:
        raw["unit"] = unit
    return ActionSpec.parse(raw, "--action-from")
