"""Tests of edopipe.sim.envs: real pybullet runs of pull, lift and bandage on a coarse mesh."""

from __future__ import annotations

import itertools
from functools import cache

import numpy as np
import pytest

from edopipe.core.records import ActionKind, Environment
from edopipe.errors import SimulationError
from edopipe.sim.cloth import Scene
from edopipe.sim.envs import EnvResult, levels, run_env, run_pull
from edopipe.sim.grid import Sample, SimConfig, load_grid

QUICK = load_grid("quick").config  # 9 x 9 mesh, short settling
CORNERS = [(10.0, 0.01), (10.0, 5.01), (46.0, 0.01), (46.0, 5.01)]  # the paper grid's corners


@cache
def run(env: str, k: float, kb: float) -> EnvResult:
    """Each corner run once per test session."""
    return run_env(env, QUICK, Sample(k, kb))


def at_obs(r: EnvResult, series: np.ndarray) -> np.ndarray:
    """The per-step series (.., M, 3) at the observation steps."""
    return series[..., np.searchsorted(r.steps, r.obs_steps), :]


@pytest.mark.parametrize(("k", "kb"), CORNERS)
def test_paper_corners_are_stable(k: float, kb: float) -> None:
    c = QUICK
    for env in ("pull", "lift", "bandage"):
        r = run(env, k, kb)
        assert np.isfinite(r.nodes).all() and np.isfinite(r.force).all()
        assert np.isfinite(r.torque).all() and np.isfinite(r.gripper_position).all()
        # nothing flies off: every node stays within a cloth diagonal of the grippers' midpoint
        mid = at_obs(r, r.gripper_position).mean(axis=0)  # (N, 3)
        assert np.linalg.norm(r.nodes - mid[:, None, :], axis=2).max() < np.hypot(0.3, 0.3)
        assert np.abs(r.force).max() < 20.0  # N; the largest pulls are a few newtons
    lift = run("lift", k, kb)
    assert lift.nodes[:, :, 2].min() > c.table_height - 0.002  # not through the table
    sphere = at_obs(lift, lift.bodies["sphere"])
    gap = np.linalg.norm(lift.nodes - sphere[:, None, :], axis=2).min()
    assert gap > 0.75 * c.sphere_radius  # not through the sphere
    assert sphere[:, 2].min() > c.table_height + 0.9 * c.sphere_radius
    assert np.hypot(sphere[:, 0], sphere[:, 1]).max() < 0.05  # it rolls a little, stays on
    band = run("bandage", k, kb)
    on = np.abs(band.nodes[:, :, 0]) <= c.cylinder_length / 2
    radial = np.hypot(band.nodes[:, :, 1], band.nodes[:, :, 2] - c.cylinder_height)
    assert radial[on].min() > 0.75 * c.cylinder_radius  # not through the cylinder


def test_pull_records_evenly_spaced_observations() -> None:
    r = run("pull", 10.0, 0.01)
    c = QUICK
    n = c.pull_observations
    assert r.environment is Environment.PULL and r.action_kind is ActionKind.DISPLACEMENT
    assert r.nodes.shape == (n, c.rows * c.cols, 3) and r.nodes.dtype == np.float32
    assert np.all(np.diff(r.obs_steps) == c.pull_steps // (n - 1))
    np.testing.assert_allclose(r.action_value, np.linspace(0, c.pull_distance, n))
    assert r.action_index.tolist() == list(range(n)) and r.action_levels == n
    # wrenches at every simulation step of the recorded phase
    assert np.all(np.diff(r.steps) == 1)
    assert r.steps[0] == r.obs_steps[0] and r.steps[-1] == r.obs_steps[-1]
    assert r.force.shape == r.torque.shape == r.gripper_position.shape == (2, len(r.steps), 3)
    # the grippers follow the commanded displacement, outward along y
    np.testing.assert_allclose(r.stretch[-1] - r.stretch[0], 2 * c.pull_distance, atol=1e-3)
    assert r.force[0, -1, 1] > 0 > r.force[1, -1, 1]  # the cloth pulls each gripper inward
    np.testing.assert_array_equal(r.t_ns(np.array([0, 1, 240])), [0, 4166666, 1_000_000_000])


def test_lift_and_bandage_record_thirty_levels() -> None:
    lift, band = run("lift", 10.0, 0.01), run("bandage", 10.0, 0.01)
    for r, kind, top in (
        (lift, ActionKind.DISPLACEMENT, QUICK.lift_max),
        (band, ActionKind.FORCE, QUICK.bandage_max_force),
    ):
        assert r.action_kind is kind and r.action_levels == 30 and r.action_max == top
        np.testing.assert_allclose(r.action_value, np.arange(30) * top / 29)
        assert len(r.nodes) == 30 and np.all(np.diff(r.steps) == 1)
    z0 = at_obs(lift, lift.gripper_position)[:, :, 2] - lift.gripper_position[:, :1, 2]
    np.testing.assert_allclose(z0, np.stack([lift.action_value] * 2), atol=2e-3)
    # level 0: held on its support, each gripper carries only its edge row's weight
    fz = at_obs(band, band.force)[:, :, 2]
    np.testing.assert_allclose(fz[:, 0], -QUICK.mass * QUICK.gravity / QUICK.rows, atol=0.03)
    # force control: from level 1 on the cloth pulls each gripper up by about a (the quick
    # grid's short settling lags a little; level 1 is held longer, for the cloth to drape)
    np.testing.assert_allclose(fz[:, 1:], np.stack([band.action_value[1:]] * 2), atol=0.08)


BAND = SimConfig(
    rows=7, cols=7, settle_steps=40, bandage_levels=3, bandage_move_steps=2, bandage_settle_steps=8
)  # a tiny bandage: about 0.1 s a run


def test_bandage_starts_flat_above_the_arm_the_same_for_every_cloth() -> None:
    c = BAND
    soft, stiff = (run_env("bandage", c, Sample(k, kb)) for k, kb in ((10.0, 0.01), (46.0, 5.01)))
    for r in (soft, stiff):
        np.testing.assert_allclose(r.action_value, [0.0, 0.5, 1.0])
        assert r.action_index.tolist() == [0, 1, 2] and np.all(np.diff(r.steps) == 1)
        radial = np.hypot(r.nodes[..., 1], r.nodes[..., 2] - c.cylinder_height)  # (N, V)
        radial[np.abs(r.nodes[..., 0]) > c.cylinder_length / 2] = np.inf  # off the cylinder
        # level 0: held flat above the arm, every node clear of it by 2 cm
        assert radial[0].min() > c.cylinder_radius + 0.02
        assert np.ptp(r.nodes[0, :, 2]) < 1e-3
        # the force levels: the cloth lies on the arm, both held edges below its axis
        assert radial[1:].min(axis=1).max() < c.cylinder_radius + 0.015
        assert at_obs(r, r.gripper_position)[:, 1:, 2].max() < c.cylinder_height
    # G0 is the same for very different cloths; under the pull they differ by centimetres
    np.testing.assert_allclose(soft.nodes[0], stiff.nodes[0], rtol=0, atol=3e-4)
    assert np.abs(soft.nodes[1:] - stiff.nodes[1:]).max(axis=(1, 2)).min() > 0.01
    # and the stiffer cloth is pulled down less at every force level
    soft_z, stiff_z = (at_obs(r, r.gripper_position)[:, 1:, 2] for r in (soft, stiff))
    assert (stiff_z > soft_z + 0.01).all()
    again = run_env("bandage", c, Sample(10.0, 0.01))
    for name in ("nodes", "force", "torque", "gripper_position", "steps"):
        np.testing.assert_array_equal(getattr(again, name), getattr(soft, name))


def test_levels_have_a_fixed_step_and_include_both_ends() -> None:
    np.testing.assert_allclose(levels(0.15, 4), [0.0, 0.05, 0.1, 0.15])


def test_higher_stiffness_stretches_less_under_the_same_pull() -> None:
    stiff = [10.0, 22.0, 34.0, 46.0]
    # force control (bandage): the same downward pull F_max lets stiffer cloth sink less
    for kb in (0.01, 5.01):
        heights = [run("bandage", k, kb).gripper_position[:, -1, 2].mean() for k in stiff]
        assert all(b > a for a, b in itertools.pairwise(heights)), (kb, heights)
    # displacement control (pull): force grows faster with stretch for stiffer cloth
    slopes = []
    for k in stiff:
        r = run("pull", k, 0.01)
        fy = r.force[:, :, 1] * [[1.0], [-1.0]]  # inward pull felt by each gripper
        half = len(r.steps) // 2  # second half of the pull, past the weight's sag
        slopes.append(np.polyfit(r.stretch[half:], fy.mean(axis=0)[half:], 1)[0])
    assert all(b > a for a, b in itertools.pairwise(slopes)), slopes


def test_bending_changes_the_lift_shape() -> None:
    for k in (10.0, 46.0):
        flat, stiff = run("lift", k, 0.01), run("lift", k, 5.01)
        moved = np.linalg.norm(flat.nodes[-1] - stiff.nodes[-1], axis=1)
        assert moved.mean() > 0.005, k  # m, mean node distance at the top level
    soft_sphere = run("lift", 10.0, 0.01).bodies["sphere"][-1, 2]
    stiff_sphere = run("lift", 10.0, 5.01).bodies["sphere"][-1, 2]
    assert stiff_sphere > soft_sphere + 0.01  # stiffer bending carries the sphere higher


def test_runs_are_deterministic() -> None:
    cfg = SimConfig(rows=5, cols=5, settle_steps=20, pull_steps=30, pull_observations=31)
    a, b = run_pull(cfg, Sample(20.0, 1.0)), run_pull(cfg, Sample(20.0, 1.0))
    for name in ("nodes", "force", "torque", "gripper_position", "steps"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


@pytest.mark.parametrize("env", ["pull", "bandage"])
def test_skipping_joint_reads_while_settling_changes_nothing(
    env: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = SimConfig(
        rows=5, cols=5, settle_steps=20, pull_steps=30, pull_observations=31, bandage_levels=3
    )
    fast = run_env(env, cfg, Sample(20.0, 1.0))
    step = Scene.step
    monkeypatch.setattr(Scene, "step", lambda self, read=True: step(self, read=True))
    every = run_env(env, cfg, Sample(20.0, 1.0))
    for name in ("nodes", "force", "torque", "gripper_position", "steps"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(every, name))


def test_an_unstable_sample_raises_with_its_parameters() -> None:
    cfg = SimConfig(rows=5, cols=5, settle_steps=60, pull_steps=30, pull_observations=31)
    with pytest.raises(
        SimulationError,
        match=r"Sample k10000.0-b0.01 \(elastic_stiffness=10000.0, bending_stiffness=0.01\) "
        r"exploded while settling \(step 60\)",
    ):
        run_pull(cfg, Sample(10000.0, 0.01))


def test_unknown_environment_is_rejected() -> None:
    with pytest.raises(ValueError, match="'swing' is not a valid Environment"):
        run_env("swing", QUICK, Sample(10.0, 0.01))
