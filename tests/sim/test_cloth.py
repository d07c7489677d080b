"""Tests of edopipe.sim.cloth: meshes, scenes, gantry force readings and synthetic clouds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edopipe.errors import SimulationError
from edopipe.sim.cloth import Obstacle, Scene, grid_mesh, surface_cloud, write_obj
from edopipe.sim.grid import Sample, SimConfig

TINY = SimConfig(rows=5, cols=4, settle_steps=0)


def test_grid_mesh_layout_and_alternating_diagonals() -> None:
    mesh = grid_mesh(4, 3, width=0.2, length=0.3)
    assert mesh.vertices.shape == (12, 3)
    assert mesh.faces.shape == (2 * 3 * 2, 3)
    # row-major: node r * cols + c; row 0 at -length/2 (gripper A), columns along x
    np.testing.assert_allclose(mesh.vertices[0], [-0.1, -0.15, 0.0])
    np.testing.assert_allclose(mesh.vertices[2], [0.1, -0.15, 0.0])
    np.testing.assert_allclose(mesh.vertices[11], [0.1, 0.15, 0.0])
    assert mesh.edge_a.tolist() == [0, 1, 2]
    assert mesh.edge_b.tolist() == [9, 10, 11]
    # The diagonal of cell (r, c) is the edge its two triangles share; it alternates.
    diagonals = []
    for cell in range(len(mesh.faces) // 2):
        shared = set(mesh.faces[2 * cell].tolist()) & set(mesh.faces[2 * cell + 1].tolist())
        r, c = divmod(cell, 2)
        a = r * 3 + c
        diagonals.append("main" if shared == {a, a + 4} else "anti")
        assert shared in ({a, a + 4}, {a + 1, a + 3})
    assert diagonals == ["main", "anti", "anti", "main", "main", "anti"]


def test_grid_mesh_needs_two_nodes_per_side() -> None:
    with pytest.raises(SimulationError, match=r"at least 2 x 2 nodes, not 1 x 5"):
        grid_mesh(1, 5, 0.3, 0.3)


def test_write_obj_round_trip(tmp_path: Path) -> None:
    mesh = grid_mesh(3, 3, 0.3, 0.3)
    text = write_obj(mesh, tmp_path / "m.obj").read_text()
    verts = [list(map(float, ln.split()[1:])) for ln in text.splitlines() if ln.startswith("v ")]
    faces = [list(map(int, ln.split()[1:])) for ln in text.splitlines() if ln.startswith("f ")]
    np.testing.assert_array_equal(np.array(verts), mesh.vertices)
    np.testing.assert_array_equal(np.array(faces) - 1, mesh.faces)


def test_scene_keeps_obj_vertex_order_and_unscaled_units() -> None:
    with Scene(TINY, Sample(20.0, 1.0), Obstacle.NONE) as scene:
        nodes = scene.read_nodes()
        expected = scene.mesh.vertices + np.array([0.0, 0.0, TINY.pull_height])
        np.testing.assert_allclose(nodes, expected, atol=1e-6)
        for g, x in zip(scene.grippers, (-TINY.length / 2, TINY.length / 2), strict=True):
            np.testing.assert_allclose(g.read().position, [0.0, x, TINY.pull_height], atol=1e-9)


@pytest.mark.parametrize("scale", [5.0, 2.0])
def test_grippers_carry_the_cloth_weight_in_si_units(scale: float) -> None:
    cfg = SimConfig(rows=5, cols=5, scale=scale)
    with Scene(cfg, Sample(30.0, 1.0), Obstacle.NONE) as scene:
        for _ in range(480):
            scene.step()
        a, b = (g.read() for g in scene.grippers)
    weight = cfg.mass * cfg.gravity
    assert a.force[2] + b.force[2] == pytest.approx(-weight, rel=0.03)  # the cloth pulls down
    assert a.force[1] == pytest.approx(-b.force[1], abs=1e-3)  # and inward, symmetrically
    assert a.force[1] > 0 > b.force[1]
    np.testing.assert_allclose(a.torque, -b.torque * [1, 1, 1], atol=5e-3)


def test_check_rejects_nan_and_explosions() -> None:
    with Scene(TINY, Sample(20.0, 1.0), Obstacle.NONE) as scene:
        nodes = scene.read_nodes()
        bad = nodes.copy()
        bad[3, 1] = np.nan
        with pytest.raises(SimulationError, match=r"Sample k20.0-b1.0 .* NaN or infinite"):
            scene.check(bad, "in a test")
        far = nodes.copy()
        far[0] += [0.0, 0.0, 10.0]
        with pytest.raises(SimulationError, match=r"exploded in a test: a cloth node is 10 m"):
            scene.check(far, "in a test")
        scene.check(nodes, "in a test")  # a sound mesh passes


def test_check_rejects_passing_through_obstacles() -> None:
    with Scene(TINY, Sample(20.0, 1.0), Obstacle.CYLINDER) as scene:
        nodes = scene.read_nodes()
        inside = nodes.copy()
        inside[5] = [0.0, 0.0, TINY.cylinder_height]  # on the cylinder's axis
        with pytest.raises(SimulationError, match=r"passed through the cylinder at step 7"):
            scene.check(inside, "at step 7")
    odd = SimConfig(rows=5, cols=5, settle_steps=0)  # a node right under the sphere
    with Scene(odd, Sample(20.0, 1.0), Obstacle.TABLE_SPHERE) as scene:
        nodes = scene.read_nodes()
        below = nodes.copy()
        below[5, 2] = odd.table_height - 0.05
        with pytest.raises(SimulationError, match=r"passed through the table"):
            scene.check(below, "now")
        above = nodes.copy()
        above[12, 2] = 0.5  # the centre node, over the sphere
        with pytest.raises(SimulationError, match=r"sphere \(it is under the cloth\)"):
            scene.check(above, "now")


def test_bandage_scene_holds_the_cloth_on_a_support_clear_of_the_cylinder() -> None:
    with Scene(TINY, Sample(20.0, 1.0), Obstacle.CYLINDER) as scene:
        top = TINY.cylinder_height + TINY.cylinder_radius
        assert scene.support is not None and scene.support_top > top
        assert scene.cloth_height == pytest.approx(scene.support_top + TINY.collision_margin)
        for _ in range(60):
            scene.step()
        nodes = scene.read_nodes()
        assert nodes[:, 2].min() > scene.support_top  # resting on it
        assert np.ptp(nodes[:, 2]) < 1e-3  # flat, the held edges level with the rest
        under = nodes.copy()
        under[5, 2] = scene.support_top - 0.02  # below the support, above the cylinder
        with pytest.raises(SimulationError, match=r"passed through the support now"):
            scene.check(under, "now")
        scene.remove_support()
        assert scene.support is None
        scene.check(under, "now")  # gone: nothing to pass through
        for _ in range(120):
            scene.step()
        assert scene.read_nodes()[:, 2].min() < top  # the cloth fell onto the cylinder
        with pytest.raises(SimulationError, match="no support to remove"):
            scene.remove_support()


def test_surface_cloud_is_on_the_surface_with_noise_and_holes() -> None:
    mesh = grid_mesh(6, 6, 0.3, 0.3)
    kw = dict(points=4000, noise=0.001, holes=2, hole_radius=0.03)
    pts = surface_cloud(mesh.vertices, mesh.faces, np.random.default_rng(1), **kw)
    assert pts.dtype == np.float32 and pts.shape[1] == 3
    assert 3000 < len(pts) < 4000  # the holes removed some points
    assert np.abs(pts[:, 2]).max() < 0.006  # noise of 1 mm around the flat sheet
    assert np.abs(pts[:, :2]).max() < 0.16
    again = surface_cloud(mesh.vertices, mesh.faces, np.random.default_rng(1), **kw)
    np.testing.assert_array_equal(pts, again)
    other = surface_cloud(mesh.vertices, mesh.faces, np.random.default_rng(2), **kw)
    assert not np.array_equal(pts, other)
