"""Benchmarks of the simulate stage.

- overhead of ``simulate`` (recording, encoding, hashing, writing) against raw pybullet
  stepping of the same scene with the same commands for the same number of steps, on the
  pull episode at the paper's mesh size (the cheapest steps, so the largest relative
  overhead); target <= 1.10x;
- speed-up of 2 process workers against 1 on the quick grid (three environments); target >= 1.8x;
- episodes per minute of each environment at the paper's mesh size, and from them the wall
  time of the whole paper grid (143 samples x 3 environments) on 1 and on 2 workers.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

from benchmarks.common import Row, interleaved
from edopipe.core.records import Environment
from edopipe.sim.cloth import Obstacle, Scene
from edopipe.sim.grid import Grid, Sample, SimConfig, load_grid
from edopipe.sim.run import simulate

SAMPLE = Sample(28.0, 2.51)  # the middle of the paper grid


def _raw_pull(config: SimConfig) -> None:
    """The pull episode's scene and commands, stepped with bare pybullet calls."""
    with Scene(config, SAMPLE, Obstacle.NONE) as scene:
        p, cid = scene.p, scene.client
        a, b = scene.grippers
        s, force = config.scale, config.gripper_max_force * config.scale
        for _ in range(config.settle_steps):
            p.stepSimulation(physicsClientId=cid)
        for i in range(1, config.pull_steps + 1):
            d = config.pull_distance * (i / config.pull_steps) * s
            for g, y in ((a, -d), (b, d)):
                p.setJointMotorControlArray(
                    g.body, [0, 1, 2], p.POSITION_CONTROL, targetPositions=[0.0, y, 0.0],
                    forces=[force] * 3, positionGains=[config.gripper_position_gain] * 3,
                    physicsClientId=cid,
                )  # fmt: skip
            p.stepSimulation(physicsClientId=cid)


def _raw_lift(config: SimConfig) -> None:
    """The lift episode's scene and level commands, stepped with bare pybullet calls."""
    with Scene(config, SAMPLE, Obstacle.TABLE_SPHERE) as scene:
        p, cid = scene.p, scene.client
        s, force = config.scale, config.gripper_max_force * config.scale
        gains = [config.gripper_position_gain] * 3

        def hold(z: float) -> None:
            for g in scene.grippers:
                p.setJointMotorControlArray(
                    g.body, [0, 1, 2], p.POSITION_CONTROL, targetPositions=[0.0, 0.0, z * s],
                    forces=[force] * 3, positionGains=gains, physicsClientId=cid,
                )  # fmt: skip

        for _ in range(config.settle_steps):
            p.stepSimulation(physicsClientId=cid)
        prev, move = 0.0, config.lift_move_steps
        for j in range(config.lift_levels):
            target = j * config.lift_max / (config.lift_levels - 1)
            for i in range(1, move + 1):
                hold(prev + (target - prev) * i / move)
                p.stepSimulation(physicsClientId=cid)
            hold(target)
            for _ in range(config.lift_settle_steps):
                p.stepSimulation(physicsClientId=cid)
            prev = target


def _one(grid: Grid, env: Environment, out: Path) -> float:
    t0 = time.perf_counter()
    report = simulate(
        [env], grid, out, workers=1, executor="serial", overwrite=True, progress=False
    )
    report.raise_for_failures()
    return time.perf_counter() - t0


def run() -> list[Row]:
    """Measure and return the rows."""
    paper = load_grid("paper")
    one = dataclasses.replace(paper, name="bench", samples=(SAMPLE,))
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="edopipe-bench-") as tmp:
        out = Path(tmp)
        ours, ref = interleaved(
            lambda: _one(one, Environment.PULL, out / "pull"),
            lambda: _raw_pull(paper.config),
            repeat=3,
        )
        rows.append(
            Row(
                "simulate vs raw pybullet (pull, 15x15)", ours, ref, "s", "<= 1.10x", True,
                "recording, encoding, hashing and writing one episode",
            )
        )  # fmt: skip

        short = dataclasses.replace(one, config=dataclasses.replace(paper.config, lift_levels=10))
        ours, ref = interleaved(
            lambda: _one(short, Environment.LIFT, out / "lift10"),
            lambda: _raw_lift(short.config),
            repeat=2,
        )
        rows.append(
            Row(
                "simulate vs raw pybullet (lift, 15x15, 10 levels)", ours, ref, "s", "<= 1.10x",
                True, "contact-heavy steps dominate; best of 2",
            )
        )  # fmt: skip

        quick = load_grid("quick")

        def pool(workers: int) -> None:
            simulate(
                "pull,lift,bandage", quick, out / f"w{workers}", workers=workers,
                executor="process", overwrite=True, progress=False,
            ).raise_for_failures()  # fmt: skip

        # best of 3, interleaved: other load on the machine only ever slows a run down
        one_worker, two_workers = interleaved(lambda: pool(1), lambda: pool(2), repeat=3)
        speedup = one_worker / two_workers
        rows.append(
            Row(
                f"simulate 2 workers vs 1 (quick grid, {3 * len(quick)} episodes)",
                one_worker, two_workers, "s", ">= 1.8x", False,
                "ratio = speed-up; best of 3, a new pool each time",
            )
        )  # fmt: skip

        per_env = {}
        for env in (Environment.PULL, Environment.LIFT, Environment.BANDAGE):
            per_env[env] = _one(one, env, out / env.value)
            rows.append(
                Row(
                    f"episodes/min, {env.value} (15x15, 1 worker)", 60.0 / per_env[env], 0.0,
                    "1/min", "", False, f"{per_env[env]:.1f} s per episode; no reference",
                )
            )  # fmt: skip
        serial_min = len(paper) * sum(per_env.values()) / 60.0
        rows.append(
            Row(
                "paper grid wall time, 2 workers vs 1 (extrapolated)", serial_min / speedup,
                serial_min, "min", "", True,
                f"{len(paper)} samples x 3 envs from the per-episode times above and the "
                f"measured {speedup:.2f}x speed-up",
            )
        )  # fmt: skip
    return rows
