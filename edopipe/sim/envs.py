"""The three simulated environments: pull (the exploratory action), lift and bandage.

Each run builds a fresh scene (pybullet cannot restore cloth state), lets the cloth settle
for ``settle_steps`` with both grippers holding still, and then records:

- **pull**: both grippers move outward along y (A to -y, B to +y) by ``pull_distance`` at
  constant speed over ``pull_steps``. ``pull_observations`` evenly spaced observations (the
  state before the pull, then every ``pull_steps / (pull_observations - 1)`` steps) hold the
  mesh; the action of each is the displacement of each gripper from its start [m].
- **lift**: the cloth lies flat on a table with a sphere on its centre; both grippers rise by
  a displacement a_j = j * lift_max / (lift_levels - 1), j = 0 .. lift_levels - 1. Each level
  is reached in ``lift_move_steps`` (linear ramp) and held for ``lift_settle_steps``; the state
  at the end of the hold is the observation of that level.
- **bandage**: a horizontal cylinder along x (the arm) lies under the cloth. Level 0
  (a_0 = 0 N) is the cloth before contact, held flat above the arm: it settles for
  ``settle_steps`` on a thin static support (its top ``SUPPORT_GAP`` radii plus two
  collision margins above the cylinder's top; see :class:`~edopipe.sim.cloth.Scene`) with
  both gripped edges held level with it under position control, so no spring is stretched
  and G0 is the same for every cloth up to contact jitter of about 0.1 mm (hung from its two
  edges, a cloth would sag by 5-10 cm, by its stiffness). With the default geometry the
  cloth is 0.365 m high, every node at least R + 0.025 m from the cylinder's axis, and the
  grippers carry only their edge rows' weight. Level 0 is held ``bandage_move_steps +
  bandage_settle_steps`` and observed. Then the support is removed and, from level 1 on,
  both grippers hold x and y and pull down with a force
  a_j = j * bandage_max_force / (bandage_levels - 1) [N each] under torque control of the z
  joint (its velocity motor off, the link weight compensated): the cloth falls onto the
  cylinder and is pulled down over it. Each force is ramped over ``bandage_move_steps`` and
  held for ``bandage_settle_steps``; level 1 is held another ``2 * settle_steps`` for the
  cloth to drape and draw taut.

Wrenches and gripper positions are recorded at every simulation step of the recorded phase
(from the first observation to the last); the unrecorded settling before it only sets up the
scene. Positions are in metres, forces in newtons, both unscaled.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from edopipe.core.records import ActionKind, Environment
from edopipe.errors import SimulationError
from edopipe.sim.cloth import Obstacle, Scene, gantry_wrench
from edopipe.sim.grid import Sample, SimConfig

GRIPPERS = ("a", "b")
"""Sensor ids of the grippers: A holds row 0 (at -y), B the last row (at +y)."""


@dataclass(frozen=True, eq=False)
class EnvResult:
    """The recording of one environment run, in unscaled SI units.

    Observations (N of them) hold the mesh and the action; the per-step series (M steps) hold
    gripper positions and wrenches, index 0 = gripper A, 1 = gripper B.
    """

    environment: Environment
    sample: Sample
    config: SimConfig
    obs_steps: NDArray[np.int64]  # (N,) simulation step of each observation
    nodes: NDArray[np.float32]  # (N, rows * cols, 3) m, .obj vertex order
    action_kind: ActionKind
    action_value: NDArray[np.float64]  # (N,) m or N
    action_index: NDArray[np.int64]  # (N,)
    action_levels: int
    action_max: float
    steps: NDArray[np.int64]  # (M,) simulation step of each per-step sample
    gripper_position: NDArray[np.float64]  # (2, M, 3) m
    force: NDArray[np.float64]  # (2, M, 3) N, exerted by the cloth on the gripper
    torque: NDArray[np.float64]  # (2, M, 3) N m, about the gripper point
    bodies: dict[str, NDArray[np.float64]] = field(default_factory=dict)  # name -> (M, 3) m
    total_steps: int = 0  # steps simulated, settling included
    node_speed: NDArray[np.float64] | None = None  # (N,) m/s, fastest node at each observation

    def t_ns(self, steps: NDArray[np.int64]) -> NDArray[np.int64]:
        """Simulation time of steps, in integer nanoseconds."""
        return (np.asarray(steps, np.int64) * 1_000_000_000) // self.config.rate_hz

    @property
    def stretch(self) -> NDArray[np.float64]:
        """Distance between the two grippers at each per-step sample [m]."""
        return np.asarray(
            np.linalg.norm(self.gripper_position[1] - self.gripper_position[0], axis=1)
        )


class _Recorder:
    """Collects per-step readings and observations while a scene runs."""

    def __init__(self, scene: Scene, env: Environment, bodies: tuple[str, ...] = ()) -> None:
        self.scene = scene
        self.env = env
        self.step_no = 0
        self.bodies = bodies
        self.steps: list[int] = []
        self.raw: tuple[list[tuple[float, ...]], list[tuple[float, ...]]] = ([], [])
        self.body_pos: dict[str, list[NDArray[np.float64]]] = {b: [] for b in bodies}
        self.obs_steps: list[int] = []
        self.nodes: list[NDArray[np.float64]] = []
        self.values: list[float] = []
        self.indices: list[int] = []
        self.speeds: list[float] = []

    def advance(self, record: bool, *, read: bool = True) -> None:
        """Step once; record the grippers when ``record`` (``read``: see :meth:`Scene.step`)."""
        self.scene.step(read=read or record)
        self.step_no += 1
        if record:
            self.sample()

    def settle(self, n: int) -> None:
        """Step ``n`` times without recording, then check the cloth."""
        for i in range(n):
            # The joints are read on the last two steps only: enough for the next sample.
            self.advance(False, read=i >= n - 2)
        self.scene.check(self.scene.read_nodes(), f"while settling (step {self.step_no})")

    def sample(self) -> None:
        """Record the grippers (and tracked bodies) now."""
        self.steps.append(self.step_no)
        for i, g in enumerate(self.scene.grippers):
            self.raw[i].append(g.raw())
        for b in self.bodies:
            self.body_pos[b].append(self.scene.read_sphere())

    def observe(self, value: float, index: int, before: NDArray[np.float64] | None = None) -> None:
        """Record the mesh as an observation with its action; check stability.

        ``before`` is the mesh one step earlier, to measure how settled the cloth is."""
        nodes = self.scene.read_nodes()
        self.scene.check(nodes, f"at observation {index} (step {self.step_no})")
        speed = np.nan
        if before is not None:
            speed = float(np.linalg.norm(nodes - before, axis=1).max()) * self.scene.config.rate_hz
        self.speeds.append(speed)
        self.obs_steps.append(self.step_no)
        self.nodes.append(nodes)
        self.values.append(value)
        self.indices.append(index)

    def result(self, kind: ActionKind, levels: int, max_value: float) -> EnvResult:
        """Freeze what was recorded."""
        readings = [
            gantry_wrench(np.array(raw, np.float64), g.base, self.scene.config)
            for raw, g in zip(self.raw, self.scene.grippers, strict=True)
        ]
        positions = np.array([r[0] for r in readings], np.float64)
        forces = np.array([r[1] for r in readings], np.float64)
        torques = np.array([r[2] for r in readings], np.float64)
        if not (np.isfinite(forces).all() and np.isfinite(torques).all()):
            smp = self.scene.sample
            raise SimulationError(
                f"Sample {smp.sample_id} (elastic_stiffness={smp.elastic_stiffness}, "
                f"bending_stiffness={smp.bending_stiffness}) became unstable in {self.env.value}: "
                "the gripper forces are not finite. Use a smaller time step (a higher rate_hz) "
                "or a lower stiffness."
            )
        return EnvResult(
            environment=self.env,
            sample=self.scene.sample,
            config=self.scene.config,
            obs_steps=np.array(self.obs_steps, np.int64),
            nodes=np.array(self.nodes, np.float32),
            action_kind=kind,
            action_value=np.array(self.values, np.float64),
            action_index=np.array(self.indices, np.int64),
            action_levels=levels,
            action_max=max_value,
            steps=np.array(self.steps, np.int64),
            gripper_position=positions,
            force=forces,
            torque=torques,
            bodies={b: np.array(v, np.float64) for b, v in self.body_pos.items()},
            total_steps=self.step_no,
            node_speed=np.array(self.speeds, np.float64),
        )


def levels(max_value: float, n: int) -> NDArray[np.float64]:
    """The n action levels 0, max/(n-1), ..., max (fixed step, both ends included)."""
    return np.asarray(np.arange(n, dtype=np.float64) * (max_value / (n - 1)))


def run_pull(config: SimConfig, sample: Sample) -> EnvResult:
    """The pulling exploratory action: grippers pull the edges apart in the cloth plane."""
    with Scene(config, sample, Obstacle.NONE) as scene:
        rec = _Recorder(scene, Environment.PULL)
        rec.settle(config.settle_steps)
        a, b = scene.grippers
        every = config.pull_steps // (config.pull_observations - 1)
        rec.sample()
        rec.observe(0.0, 0)
        for i in range(1, config.pull_steps + 1):
            d = config.pull_distance * (i / config.pull_steps)
            a.hold([0.0, -d, 0.0])
            b.hold([0.0, d, 0.0])
            rec.advance(True)
            if i % every == 0:
                rec.observe(d, i // every)
        return rec.result(ActionKind.DISPLACEMENT, config.pull_observations, config.pull_distance)


def _levels_run(
    rec: _Recorder,
    values: NDArray[np.float64],
    move: int,
    hold: int,
    command: Callable[[float], None],
    *,
    first: int = 0,
    first_extra: int = 0,
) -> None:
    """Ramp to each level in ``move`` steps (from 0 for the first), hold ``hold`` steps and
    observe, every step recorded. ``first`` is the level index of ``values[0]``; the first
    level is held ``first_extra`` steps longer."""
    prev = 0.0
    for j, target in enumerate(values.tolist()):
        for i in range(1, move + 1):
            command(prev + (target - prev) * i / move)
            rec.advance(True)
        command(target)
        for _ in range(hold - 1 + (first_extra if j == 0 else 0)):
            rec.advance(True)
        before = rec.scene.read_nodes()
        rec.advance(True)
        rec.observe(target, first + j, before)
        prev = target


def run_lift(config: SimConfig, sample: Sample) -> EnvResult:
    """Lifting: both grippers rise by a in [0, lift_max] with a sphere on the cloth."""
    with Scene(config, sample, Obstacle.TABLE_SPHERE) as scene:
        rec = _Recorder(scene, Environment.LIFT, bodies=("sphere",))
        rec.settle(config.settle_steps)
        rec.sample()

        def lift(a: float) -> None:
            for g in scene.grippers:
                g.hold([0.0, 0.0, a])

        values = levels(config.lift_max, config.lift_levels)
        _levels_run(rec, values, config.lift_move_steps, config.lift_settle_steps, lift)
        return rec.result(ActionKind.DISPLACEMENT, config.lift_levels, config.lift_max)


def run_bandage(config: SimConfig, sample: Sample) -> EnvResult:
    """Partial bandage: the cloth, held flat above a cylinder, is pulled down over it with a
    force a; level 0 is the cloth before contact."""
    with Scene(config, sample, Obstacle.CYLINDER) as scene:
        rec = _Recorder(scene, Environment.BANDAGE)
        rec.settle(config.settle_steps)
        rec.sample()

        def hold(_: float) -> None:
            for g in scene.grippers:
                g.hold([0.0, 0.0, 0.0])

        def pull(f: float) -> None:
            for g in scene.grippers:
                g.pull_down(f)

        values = levels(config.bandage_max_force, config.bandage_levels)
        move, settle = config.bandage_move_steps, config.bandage_settle_steps
        _levels_run(rec, values[:1], move, settle, hold)
        scene.remove_support()
        pull(0.0)
        _levels_run(
            rec, values[1:], move, settle, pull, first=1, first_extra=2 * config.settle_steps
        )
        return rec.result(ActionKind.FORCE, config.bandage_levels, config.bandage_max_force)


RUNNERS: dict[Environment, Callable[[SimConfig, Sample], EnvResult]] = {
    Environment.PULL: run_pull,
    Environment.LIFT: run_lift,
    Environment.BANDAGE: run_bandage,
}


def run_env(env: Environment | str, config: SimConfig, sample: Sample) -> EnvResult:
    """Run one environment on one sample."""
    return RUNNERS[Environment(env)](config, sample)
