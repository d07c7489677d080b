"""Sample grids and the simulator configuration.

A *sample* is one cloth: an elastic (spring) stiffness and a bending stiffness. Everything else
(mass, size, mesh resolution, scene geometry, step counts) is fixed per grid in a
:class:`SimConfig`. Grids are TOML files: the built-in ``paper`` and ``quick`` grids live in
``pipelines/grids/`` and ship as package data (found with :func:`edopipe.runtime.builtin.grids_dir`,
from any directory); any other path is read as a user grid.

Units: every length, mass, force and time in :class:`SimConfig` is unscaled SI (m, kg, N, s).
The pybullet world is built ``scale`` times larger (the paper scales by 5 for stability) in a
consistent unit system: lengths and gravity are multiplied by ``scale``, masses and times are
unchanged, so forces in the scaled world are ``scale`` times larger, torques ``scale**2``
times, and spring stiffnesses (N/m) and damping (N s/m) are unchanged. Positions and forces
are reported divided back, in unscaled SI units; only margins and solver tolerances, which
pybullet keeps absolute, feel the scale.

The paper grid. The paper states stiffness in [10, 45] with step 3 and bending in
[0.01, 5.01] with step 0.5 for "143 unique samples"; those ranges give 12 x 11 = 132. We keep
both stated steps and extend the stiffness range by one step, to 10, 13, ..., 46 (13 values),
so 13 x 11 = 143 samples; ``edopipe simulate --grid paper --dry-run`` prints them.

Choices the paper leaves open (defaults below; the paper grid uses a 15 x 15 mesh, the quick
grid 9 x 9 with short settling):

- cloth 0.3 m x 0.3 m, 0.3 kg. A lighter cloth (0.1 kg) let the 50 g sphere push the stiffest
  corner (k = 46) through the table: pybullet's contacts need the node-to-sphere mass ratio
  this high;
- pull: each gripper moves 0.03 m outward over 1 s (20 % total strain), 41 observations;
- lift: D_max = 0.15 m (half the cloth): every corner of the grid lifts the sphere off the
  table by the last level, soft bending late and stiff bending early;
- bandage: F_max = 1.0 N per gripper: the softest cloth sinks about 6 cm under it and the
  stiffest about 2 cm, well inside the stable range (pull forces of the grid reach 1.5-8 N);
- gantry links of 0.1 kg: lighter tips are dragged off their position target by the cloth
  (the error grows like F dt^2 / m), heavier ones slow the force-controlled joint.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from edopipe.core.records import check_name
from edopipe.errors import ConfigError
from edopipe.runtime.builtin import grids_dir

BUILTIN_GRIDS = ("paper", "quick")
"""Names of the grids shipped in ``pipelines/grids/`` (package data, see
:mod:`edopipe.runtime.builtin`)."""


@dataclass(frozen=True)
class SimConfig:
    """Every simulator parameter, in unscaled SI units; one config holds for a whole grid."""

    # world
    scale: float = 5.0  # the pybullet world is built this many times larger
    rate_hz: int = 240  # simulation steps per second (dt = 1 / rate_hz)
    gravity: float = 9.81  # m/s^2
    # cloth
    rows: int = 15  # mesh nodes along y, from gripper A's edge (row 0) to gripper B's
    cols: int = 15  # mesh nodes along x, along the gripped edges
    width: float = 0.3  # m, along x (the gripped edges)
    length: float = 0.3  # m, along y (between the grippers)
    mass: float = 0.3  # kg, whole cloth
    damping: float = 0.1  # springDampingStiffness
    friction: float = 0.5
    collision_margin: float = 0.005  # m
    face_contact: bool = True  # pybullet useFaceContact (contacts on faces, not only nodes)
    # grippers: gantries with three prismatic joints (x, y, z), no collision shapes
    gripper_link_mass: float = 0.1  # kg per gantry link
    gripper_max_force: float = 100.0  # N, position-control motor limit per joint
    gripper_position_gain: float = 1.0  # pybullet positionGain of the joint motors
    gripper_force_damping: float = 2.0  # N s/m, damping of the force-controlled z joint
    settle_steps: int = 240  # steps of rest before any recording starts
    # pull (exploratory action): each gripper moves outward by pull_distance along y
    pull_height: float = 0.5  # m
    pull_distance: float = 0.03  # m per gripper
    pull_steps: int = 240
    pull_observations: int = 41  # evenly spaced over the pull, both ends included
    # lift: cloth on a table, a sphere at its centre; grippers rise by a in [0, lift_max]
    lift_levels: int = 30
    lift_max: float = 0.15  # m, D_max
    lift_move_steps: int = 12
    lift_settle_steps: int = 60
    table_height: float = 0.0  # m, top of the table
    sphere_radius: float = 0.04  # m
    sphere_mass: float = 0.05  # kg
    # bandage: cloth over a horizontal cylinder along x; downward pull a in [0, bandage_max_force]
    bandage_levels: int = 30
    bandage_max_force: float = 1.0  # N per gripper, F_max
    bandage_move_steps: int = 12
    bandage_settle_steps: int = 60
    cylinder_radius: float = 0.04  # m
    cylinder_length: float = 0.5  # m
    cylinder_height: float = 0.3  # m, height of the axis
    # stability checks
    explode_factor: float = 3.0  # a node farther than this x the cloth diagonal is "exploded"
    penetration_tolerance: float = 0.5  # fraction of an obstacle's radius a node may sink in
    # synthetic point clouds (only with cloud=True)
    cloud_points: int = 2048
    cloud_noise: float = 0.002  # m, standard deviation of the Gaussian noise per axis
    cloud_holes: int = 3
    cloud_hole_radius: float = 0.03  # m

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.type == "int" and (not isinstance(value, int) or isinstance(value, bool)):
                raise ConfigError(
                    f"Simulator parameter {f.name} must be an integer, not {value!r}."
                )
            if f.type == "bool" and not isinstance(value, bool):
                raise ConfigError(
                    f"Simulator parameter {f.name} must be true or false, not {value!r}."
                )
            if f.type == "float":
                if isinstance(value, bool) or not isinstance(value, int | float):
                    raise ConfigError(
                        f"Simulator parameter {f.name} must be a number, not {value!r}."
                    )
                if not math.isfinite(value):
                    raise ConfigError(f"Simulator parameter {f.name} must be finite, not {value}.")
                object.__setattr__(self, f.name, float(value))
        positive = [
            "scale", "rate_hz", "gravity", "width", "length", "mass", "collision_margin",
            "gripper_link_mass", "gripper_max_force", "gripper_position_gain", "pull_steps",
            "pull_distance", "lift_max", "sphere_radius", "sphere_mass", "bandage_max_force",
            "cylinder_radius", "cylinder_length", "explode_factor", "lift_settle_steps",
            "bandage_settle_steps",
        ]  # fmt: skip
        for name in positive:
            if getattr(self, name) <= 0:
                raise ConfigError(
                    f"Simulator parameter {name} must be positive, not {getattr(self, name)}."
                )
        for name in ("rows", "cols"):
            if getattr(self, name) < 3:
                raise ConfigError(f"The mesh needs at least 3 {name}, not {getattr(self, name)}.")
        for name in ("lift_levels", "bandage_levels", "pull_observations"):
            if getattr(self, name) < 2:
                raise ConfigError(f"Simulator parameter {name} must be at least 2.")
        if self.pull_steps % (self.pull_observations - 1):
            raise ConfigError(
                f"pull_steps ({self.pull_steps}) must be a multiple of pull_observations - 1 "
                f"({self.pull_observations - 1}) so the observations are evenly spaced in steps."
            )
        for name in ("settle_steps", "lift_move_steps", "bandage_move_steps", "cloud_holes"):
            if getattr(self, name) < 0:
                raise ConfigError(f"Simulator parameter {name} must not be negative.")
        if self.cloud_points < 1:
            raise ConfigError("Simulator parameter cloud_points must be at least 1.")

    @property
    def dt(self) -> float:
        """Simulation time step in seconds."""
        return 1.0 / self.rate_hz

    def to_dict(self) -> dict[str, Any]:
        """All parameters as a plain dict (for the episode metadata)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, where: str) -> SimConfig:
        """Build from a mapping of overrides; raise ConfigError naming unknown keys."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(
                f"{where}: unknown simulator parameter(s) {', '.join(unknown)}; "
                f"known ones are: {', '.join(sorted(known))}."
            )
        try:
            return cls(**dict(data))
        except ConfigError as err:
            raise ConfigError(f"{where}: {err}") from err


def _fmt(value: float) -> str:
    """Shortest decimal form with at least one decimal: 10.0, 0.51."""
    return repr(float(value))


@dataclass(frozen=True)
class Sample:
    """One cloth of a grid: its stiffness parameters; the id is derived from them."""

    elastic_stiffness: float
    bending_stiffness: float
    sample_id: str = ""

    def __post_init__(self) -> None:
        for name in ("elastic_stiffness", "bending_stiffness"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"The {name} of a sample must be a number, not {value!r}.")
            if not math.isfinite(value) or value < 0:
                raise ConfigError(f"The {name} of a sample must be finite and >= 0, not {value}.")
            object.__setattr__(self, name, round(float(value), 9))
        if not self.sample_id:
            sid = f"k{_fmt(self.elastic_stiffness)}-b{_fmt(self.bending_stiffness)}"
            object.__setattr__(self, "sample_id", sid)
        check_name(self.sample_id, "sample id")

    def physical(self, config: SimConfig) -> dict[str, float]:
        """Ground-truth physical parameters of this cloth, for the episode metadata."""
        return {
            "elastic_stiffness": self.elastic_stiffness,
            "bending_stiffness": self.bending_stiffness,
            "damping_stiffness": config.damping,
            "mass": config.mass,
            "width": config.width,
            "length": config.length,
            "friction": config.friction,
        }


@dataclass(frozen=True)
class Grid:
    """A named list of samples and the simulator configuration they share."""

    name: str
    samples: tuple[Sample, ...]
    config: SimConfig = field(default_factory=SimConfig)
    description: str = ""

    def __post_init__(self) -> None:
        seen: dict[str, Sample] = {}
        for s in self.samples:
            if s.sample_id in seen:
                raise ConfigError(
                    f"Grid {self.name!r} has two samples with id {s.sample_id!r}; "
                    "remove the duplicate value."
                )
            seen[s.sample_id] = s
        if not self.samples:
            raise ConfigError(f"Grid {self.name!r} has no samples; give at least one value.")

    def __len__(self) -> int:
        return len(self.samples)

    def __iter__(self) -> Iterator[Sample]:
        return iter(self.samples)

    @property
    def stiffness_values(self) -> list[float]:
        """Distinct elastic stiffness values, sorted."""
        return sorted({s.elastic_stiffness for s in self.samples})

    @property
    def bending_values(self) -> list[float]:
        """Distinct bending stiffness values, sorted."""
        return sorted({s.bending_stiffness for s in self.samples})

    def with_config(self, **overrides: Any) -> Grid:
        """A copy whose config has the given parameters replaced."""
        config = SimConfig.from_mapping(
            {**self.config.to_dict(), **overrides}, where=f"grid {self.name}"
        )
        return dataclasses.replace(self, config=config)

    def rows(self) -> list[dict[str, Any]]:
        """One dict per sample (id and parameters), for printing the grid as a table."""
        return [
            {
                "sample_id": s.sample_id,
                "elastic_stiffness": s.elastic_stiffness,
                "bending_stiffness": s.bending_stiffness,
            }
            for s in self.samples
        ]


def _axis(value: Any, name: str, where: str) -> list[float]:
    """Values of one grid axis: a list, or a table {start, stop, step} / {start, stop, num}."""
    if isinstance(value, int | float) and not isinstance(value, bool):
        return [float(value)]
    if isinstance(value, list):
        if not value or not all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value
        ):
            raise ConfigError(f"{where}: [grid] {name} must be a non-empty list of numbers.")
        return [float(v) for v in value]
    if isinstance(value, dict):
        keys = set(value)
        if keys == {"start", "stop", "step"}:
            start, stop, step = (float(value[k]) for k in ("start", "stop", "step"))
            if step <= 0 or stop < start:
                raise ConfigError(
                    f"{where}: [grid] {name} needs start <= stop and a positive step, not {value}."
                )
            n = math.floor((stop - start) / step + 1e-9) + 1
            return [round(start + i * step, 9) for i in range(n)]
        if keys == {"start", "stop", "num"}:
            num = value["num"]
            if not isinstance(num, int) or num < 1:
                raise ConfigError(f"{where}: [grid] {name}.num must be a positive integer.")
            lin = np.linspace(float(value["start"]), float(value["stop"]), num)
            return [round(float(v), 9) for v in lin]
    raise ConfigError(
        f"{where}: [grid] {name} must be a number, a list of numbers, or a table with "
        "start, stop and step (stop included) or start, stop and num."
    )


def parse_grid(data: Mapping[str, Any], *, name: str, where: str) -> Grid:
    """Build a grid from parsed TOML: ``[sim]`` overrides and ``[grid]`` axes."""
    unknown = sorted(set(data) - {"name", "description", "sim", "grid"})
    if unknown:
        raise ConfigError(
            f"{where}: unknown top-level key(s) {', '.join(unknown)}; "
            "use name, description, [sim] and [grid]."
        )
    sim = data.get("sim", {})
    axes = data.get("grid")
    if not isinstance(sim, dict) or not isinstance(axes, dict):
        raise ConfigError(
            f"{where}: a grid file needs a [grid] table (and optionally [sim]); see "
            "pipelines/grids/quick.toml for an example."
        )
    bad = sorted(set(axes) - {"elastic_stiffness", "bending_stiffness"})
    missing = sorted({"elastic_stiffness", "bending_stiffness"} - set(axes))
    if bad or missing:
        raise ConfigError(
            f"{where}: [grid] must give exactly elastic_stiffness and bending_stiffness"
            + (f"; unknown: {', '.join(bad)}" if bad else "")
            + (f"; missing: {', '.join(missing)}" if missing else "")
            + "."
        )
    ks = _axis(axes["elastic_stiffness"], "elastic_stiffness", where)
    kbs = _axis(axes["bending_stiffness"], "bending_stiffness", where)
    config = SimConfig.from_mapping(sim, where=where)
    try:
        samples = tuple(Sample(k, kb) for k in ks for kb in kbs)
        return Grid(
            name=str(data.get("name", name)),
            samples=samples,
            config=config,
            description=str(data.get("description", "")),
        )
    except ConfigError as err:
        raise ConfigError(f"{where}: {err}") from err


def load_grid(spec: str | Path, **overrides: Any) -> Grid:
    """Load a grid by built-in name (``paper``, ``quick``) or from a TOML file path."""
    if isinstance(spec, str) and spec in BUILTIN_GRIDS:
        path = grids_dir() / f"{spec}.toml"
        name = spec
        if not path.is_file():
            raise ConfigError(
                f"The built-in grid {spec!r} is missing: {path.name} is not in {path.parent}; "
                "reinstall edopipe (pip install edopipe, or pip install -e . in its source tree)."
            )
    else:
        path = Path(spec)
        name = path.stem
        if not path.is_file():
            raise ConfigError(
                f"Grid {str(spec)!r} is neither a built-in grid ({', '.join(BUILTIN_GRIDS)}) "
                "nor an existing TOML file; check the name or path."
            )
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise ConfigError(f"Grid file {path.name} could not be read as TOML ({err}).") from err
    grid = parse_grid(data, name=name, where=f"grid file {path.name}")
    return grid.with_config(**overrides) if overrides else grid


def grid_from_values(
    name: str,
    elastic_stiffness: Sequence[float],
    bending_stiffness: Sequence[float],
    config: SimConfig | None = None,
) -> Grid:
    """A grid of every combination of the given values (for tests and the CLI flags)."""
    return Grid(
        name=name,
        samples=tuple(Sample(k, kb) for k in elastic_stiffness for kb in bending_stiffness),
        config=config or SimConfig(),
    )
