"""The rendered depth camera: exact geometry, its noise and lost depth, and graphs through it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from edopipe.preprocess.graphs import GripperPose, graph_from_cloud
from edopipe.preprocess.mesh import grid_on_mesh
from edopipe.sim import depthcam as dc
from edopipe.sim.cloth import grid_mesh
from edopipe.sim.sensors import D435, NO_CAMERA_NOISE, DepthCamera, stream_rng

WIDTH, LENGTH, HEIGHT = 0.3, 0.3, 0.5  # the simulated cloth: jaws hold its whole width
A, B = np.array([0.0, -LENGTH / 2, HEIGHT]), np.array([0.0, LENGTH / 2, HEIGHT])


def _rng(key: str = "s") -> np.random.Generator:
    return stream_rng(0, key, "pull", "camera")


def _cloth(sag: float = 0.0, n: int = 31) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A cloth held at A and B, flat or sagging on a circular arc of depth ``sag``, meshed
    evenly in arc length: vertices, faces and rest (u along A -> B, v along the jaw)."""
    mesh = grid_mesh(n, n, WIDTH, LENGTH)
    rest = mesh.vertices[:, [1, 0]]
    u = (rest[:, 0] + LENGTH / 2) / LENGTH  # 0 at A, 1 at B
    if sag == 0:
        y, z = rest[:, 0], np.full(len(u), HEIGHT)
    else:
        radius = (LENGTH**2 / 4 + sag**2) / (2 * sag)
        half = np.arcsin(LENGTH / 2 / radius)
        theta = (2 * u - 1) * half
        y, z = radius * np.sin(theta), HEIGHT - (np.cos(theta) - np.cos(half)) * radius
    return np.stack([rest[:, 1], y, z], axis=1), mesh.faces, rest


def _scene(vertices: np.ndarray, faces: np.ndarray) -> list[dc.Body]:
    bodies = [dc.Body(vertices, faces, dc.CLOTH)]
    for g, other in ((A, B), (B, A)):
        bodies += dc.gripper_bodies(g, dc.gripper_rotation(g, other, (1.0, 0, 0)), WIDTH)
    return bodies


def _view(camera: DepthCamera) -> dc.CameraView:
    return dc.CameraView.looking_at(camera, (A + B) / 2)


def _graph(view: dc.CameraView, bodies: list[dc.Body], rng: np.random.Generator) -> np.ndarray:
    cloud = dc.points_in_world(dc.render(view, bodies, rng), view.pose)
    g = graph_from_cloud(
        cloud, GripperPose(A), GripperPose(B), jaw_width=WIDTH, jaw_axis=[1, 0, 0], where="t"
    )
    return np.where(g.valid[:, None], g.positions, np.nan)


def test_the_exact_camera_sees_the_geometry_where_it_is() -> None:
    vertices, faces, _ = _cloth()
    view = _view(NO_CAMERA_NOISE)
    frame = dc.render(view, _scene(vertices, faces), _rng())
    assert frame.points.shape == (480, 848, 3) and frame.labels.shape == (480, 848)
    cloth = frame.labels == dc.CLOTH
    world = dc.points_in_world(
        dc.Frame(np.where(cloth[..., None], frame.points, np.nan), frame.labels, frame.depth),
        view.pose,
    )
    assert np.abs(world[:, 2] - HEIGHT).max() < 2e-5  # on the plane, to float32 precision
    assert (np.abs(world[:, 0]) <= WIDTH / 2 + 1e-5).all()
    # Nothing lost but the pixels that see nothing; the fingers hide the cloth's held edges.
    assert np.isnan(frame.points[frame.labels == dc.NOTHING]).all()
    assert not np.isnan(frame.points[frame.labels != dc.NOTHING]).any()
    assert (frame.labels == dc.FINGERS).sum() > 500
    assert np.abs(world[:, 1]).max() < LENGTH / 2 - 0.005  # 6 mm of each edge under a finger
    # The cloth fills what its area says: (0.3 m)^2 cos(36 deg) / (0.77 m / 424 px)^2.
    assert 15_000 < cloth.sum() < 25_000
    assert 35 <= np.degrees(np.arccos(-view.pose[2, 2])) <= 37


def test_depth_noise_grows_with_depth_and_dropouts_are_random() -> None:
    wall = dc.box((-4.0, 3.5, -4.0), (4.0, 3.6, 4.0), np.eye(4), dc.TABLE)  # 3.5 m ahead
    camera = replace(D435, offset=(0.0, -0.5, 0.0), edge_dropout=0.0, baseline=0.0)
    view = dc.CameraView.looking_at(camera, (0.0, 0.5, 0.0))  # at the origin, along +y
    near = dc.box((-2.0, 1.0, -2.0), (2.0, 1.1, 2.0), np.eye(4), dc.TABLE)  # 1 m ahead
    for body, depth in ((near, 1.0), (wall, 3.5)):
        frame = dc.render(view, [body], _rng())
        seen = ~np.isnan(frame.points[..., 2])
        err = frame.points[..., 2][seen] - frame.depth[seen]
        assert np.all(np.abs(frame.depth - depth) < 1e-4)
        # 407 040 pixels: the std within 1 %, the mean within 3 standard errors of zero.
        sigma = D435.depth_noise_at_1m * depth**2
        assert float(err.std()) == pytest.approx(sigma, rel=0.01)
        assert abs(float(err.mean())) < 3 * sigma / np.sqrt(seen.sum())
        assert float((~seen).mean()) == pytest.approx(D435.dropout, abs=0.001)


def test_depth_is_lost_beside_near_objects_and_along_edges() -> None:
    """A post 0.5 m in front of a wall 1 m away: the second imager, 5 cm to the right, cannot
    see a band of wall f B (1/0.5 - 1/1) = 21 px wide left of the post; edges lose depth."""
    wall = dc.box((-2.0, 1.0, -2.0), (2.0, 1.1, 2.0), np.eye(4), dc.TABLE)
    post = dc.box((-0.05, 0.5, -2.0), (0.05, 0.55, 2.0), np.eye(4), dc.ARM)
    camera = replace(NO_CAMERA_NOISE, offset=(0.0, -0.5, 0.0), baseline=0.05)
    view = dc.CameraView.looking_at(camera, (0.0, 0.5, 0.0))  # at the origin, along +y
    frame = dc.render(view, [wall, post], _rng())
    lost = np.isnan(frame.points[..., 2])
    row = frame.labels[240]
    left = int(np.flatnonzero(row == dc.ARM)[0])
    band = np.flatnonzero(lost[240])
    assert band.size and band.max() == left - 1  # right beside the post, on its left
    assert band.size == pytest.approx(424 * 0.05 * (1 / 0.5 - 1 / 1.0), abs=2)
    assert not lost[:, : left - 30].any() and not lost[:, left:].any()
    # Without the baseline nothing is lost; with edge losses, about that share of the edges.
    exact = dc.render(dc.CameraView(replace(camera, baseline=0.0), view.pose), [wall, post], _rng())
    assert not np.isnan(exact.points).any()
    edgy = replace(camera, baseline=0.0, edge_dropout=0.5, edge_jump=0.02)
    frame = dc.render(dc.CameraView(edgy, view.pose), [wall, post], _rng())
    lost = np.isnan(frame.points[..., 2])
    right = int(np.flatnonzero(row == dc.ARM)[-1])
    edges = [left - 1, left, right, right + 1]  # either side of each jump in depth
    assert set(np.flatnonzero(lost.any(axis=0))) == set(edges)
    assert float(lost[:, edges].mean()) == pytest.approx(0.5, abs=0.05)  # of 1920 pixels


def test_the_same_draws_give_the_same_bytes() -> None:
    vertices, faces, _ = _cloth(sag=0.03)
    view = _view(D435)
    a, b = (dc.render(view, _scene(vertices, faces), _rng()) for _ in range(2))
    assert a.points.tobytes() == b.points.tobytes()
    c = dc.render(view, _scene(vertices, faces), _rng("other"))
    assert c.points.tobytes() != a.points.tobytes()
    assert np.array_equal(np.isnan(a.points), np.isnan(b.points))


@pytest.mark.parametrize("sag", [0.0, 0.04])
def test_graphs_through_the_camera_match_the_mesh(sag: float) -> None:
    """A flat cloth and one sagging on a circular arc (meshed evenly in arc length, so the
    mesh's even nodes are what the extraction estimates), through the camera."""
    vertices, faces, rest = _cloth(sag)
    truth = grid_on_mesh(vertices[None], faces, rest)[0]
    bodies = _scene(vertices, faces)
    exact = _graph(_view(NO_CAMERA_NOISE), bodies, _rng())
    ok = ~np.isnan(exact[:, 0])
    assert ok.all()
    gap = np.linalg.norm(exact - truth, axis=1)
    if sag == 0:
        assert gap.max() < 1e-6  # a plane: exact to float32 precision
    else:
        assert gap.max() < 1e-4  # the quintic's fit of an arc: 0.03 mm
    # With noise off the camera's graph is the extraction's own result on the exact surface:
    # a dense cloud of the surface itself (1.25 mm apart) gives the same graph.
    dense = _cloth(sag, n=241)[0]
    g = graph_from_cloud(
        dense, GripperPose(A), GripperPose(B), jaw_width=WIDTH, jaw_axis=[1, 0, 0], where="t"
    )
    assert g.valid.all() and np.linalg.norm(g.positions - exact, axis=1).max() < 1e-4
    # The rig's camera: within a few millimetres of the mesh (seen: mean 0.2, max 1.3 mm).
    noisy = _graph(_view(D435), bodies, _rng())
    assert not np.isnan(noisy).any()
    err = np.linalg.norm(noisy - truth, axis=1)
    assert float(err.mean()) < 1e-3 and float(err.max()) < 3e-3


def test_simulated_scenes_hold_the_environment_obstacles() -> None:
    sim = {
        "width": WIDTH, "length": LENGTH, "table_height": 0.0, "sphere_radius": 0.04,
        "cylinder_radius": 0.04, "cylinder_length": 0.5, "cylinder_height": 0.3,
    }  # fmt: skip
    vertices, faces, _ = _cloth()
    labels = {
        env: [b.label for b in dc.sim_scene(env, sim, vertices, faces, (A, B), bodies)]
        for env, bodies in (
            ("pull", {}),
            ("lift", {"sphere": np.array([0.0, 0.0, 0.55])}),
            ("bandage", {}),
        )
    }
    hands = [dc.FINGERS, dc.HAND, dc.FINGERS, dc.HAND]
    assert labels["pull"] == [dc.CLOTH, *hands]
    assert labels["lift"] == [dc.CLOTH, *hands, dc.TABLE, dc.SPHERE]
    assert labels["bandage"] == [dc.CLOTH, *hands, dc.ARM]
    arm = dc.sim_scene("bandage", sim, vertices, faces, (A, B), {})[-1].vertices
    assert np.allclose([arm[:, 0].min(), arm[:, 0].max()], [-0.25, 0.25])
    assert np.hypot(arm[:, 1], arm[:, 2] - 0.3).max() == pytest.approx(0.04)
