"""The depth camera of :mod:`edopipe.sim.sensors`, rendered: ray casting, depth noise, lost depth.

:func:`render` casts one ray per pixel of a :class:`~edopipe.sim.sensors.DepthCamera` into a
scene of triangle meshes (:class:`Body`) with open3d's ``RaycastingScene`` (Embree's BVH:
casting an 848 x 480 frame of a simulated scene takes 20-30 ms on one core of a busy 2-core
machine, the whole frame with its noise about 50 ms, and the sample recordings are written in
a third of the time their former numpy ray casting and z-buffer took; so no hand-written ray
casting is kept), then adds what a stereo camera does to the exact depth: noise growing with
depth squared, pixels the second imager cannot see, random dropouts and depth lost along
discontinuities. It returns an organised cloud in the camera's optical frame
(z forward, x right, y down), NaN where there is no depth, with each pixel's body label.

:func:`sim_scene` builds the scene of a simulated episode at one observation: the cloth mesh,
both grippers (:func:`gripper_bodies`, the boxes the sample recordings draw too) and the
obstacles of its environment; :func:`look_at` poses the camera. Both the simulated camera of
``extract-graphs`` and the sample recordings of :mod:`edopipe.ingest.synthetic` render through here.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from edopipe.sim.sensors import DepthCamera

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]

NOTHING, TABLE, ARM, FINGERS, HAND, CLOTH, SPHERE = range(7)
"""Body labels; :data:`NOTHING` is a pixel whose ray hits nothing."""

FINGER_BOX = ((-0.005, -0.011, -0.02), (0.005, 0.011, 0.006))
"""The fingers over the clamped edge, in the gripper frame: (lo, hi) [m]. Along the jaw (x)
they are widened by half the jaw width each way, so they span it and 5 mm beyond each end;
towards the other gripper (z) they cover 6 mm of the cloth; across it (y) they are 22 mm."""
HAND_BOX = ((-0.04, -0.03, -0.11), (0.04, 0.03, -0.02))
"""The hand behind the fingers, in the gripper frame (lo, hi) [m]."""
_SHADOW_TOLERANCE = 2e-3  # of the distance to the point: what still counts as the point itself


@dataclass(frozen=True, eq=False)
class Body:
    """A triangle mesh in the world: vertices (V, 3) [m], faces (F, 3), and its label."""

    vertices: F64
    faces: NDArray[np.int64]
    label: int


@dataclass(frozen=True, eq=False)
class Frame:
    """One rendered frame: points (h, w, 3) float32 in the optical frame (NaN: no depth),
    the label of the body each pixel sees (h, w), and the exact depth (h, w) [m, inf: none]."""

    points: F32
    labels: NDArray[np.int64]
    depth: F32


def look_at(position: ArrayLike, target: ArrayLike) -> F64:
    """The 4x4 world <- optical pose of a camera at ``position`` looking at ``target``.

    World z is up and the image's x axis stays horizontal (optical z forward, x right, y down).
    """
    pos, tgt = np.asarray(position, np.float64), np.asarray(target, np.float64)
    z = tgt - pos
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-9:  # looking straight down: keep x along world x
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    pose[:3, 3] = pos
    return pose


def box(lo: ArrayLike, hi: ArrayLike, pose: F64, label: int) -> Body:
    """An axis-aligned box [lo, hi] of a frame, placed in the world by the 4x4 ``pose``."""
    lo_, hi_ = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    corners = np.array([[(hi_ if (k >> a) & 1 else lo_)[a] for a in range(3)] for k in range(8)])
    faces = np.array(
        [[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
         [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]],
        np.int64,
    )  # fmt: skip
    return Body(corners @ pose[:3, :3].T + pose[:3, 3], faces, label)


def gripper_bodies(position: ArrayLike, rotation: F64, jaw_width: float) -> tuple[Body, Body]:
    """The fingers and hand of a gripper at ``position`` with frame axes ``rotation`` (3x3,
    columns x along the jaw, z towards the other gripper), holding ``jaw_width`` of cloth."""
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, position
    (lo, hi), half = FINGER_BOX, 0.5 * jaw_width
    fingers = box((lo[0] - half, lo[1], lo[2]), (hi[0] + half, hi[1], hi[2]), pose, FINGERS)
    return fingers, box(*HAND_BOX, pose, HAND)


def gripper_rotation(a: ArrayLike, b: ArrayLike, jaw_axis: ArrayLike) -> F64:
    """Gripper A's frame axes (3x3 columns) from A and B's positions and the jaw axis (world):
    x along the jaw, z towards B. Gripper B's frame is :func:`gripper_rotation` of (b, a)."""
    z = np.asarray(b, np.float64) - np.asarray(a, np.float64)
    z /= np.linalg.norm(z)
    x = np.asarray(jaw_axis, np.float64) - (np.dot(jaw_axis, z)) * z
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _placed(legacy: Any, rotation: F64, position: ArrayLike, label: int) -> Body:
    v = np.asarray(legacy.vertices, np.float64) @ rotation.T + np.asarray(position, np.float64)
    return Body(v, np.asarray(legacy.triangles, np.int64), label)


def cylinder_x(radius: float, length: float, centre: ArrayLike, label: int) -> Body:
    """A closed cylinder along world x (an arm), ``length`` long, centred on ``centre``."""
    import open3d as o3d

    cyl = o3d.geometry.TriangleMesh.create_cylinder(radius, length, 48)  # its axis along z
    along_x = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    return _placed(cyl, along_x, centre, label)


def sphere(radius: float, centre: ArrayLike, label: int) -> Body:
    """A sphere of ``radius`` at ``centre``."""
    import open3d as o3d

    ball = o3d.geometry.TriangleMesh.create_sphere(radius, 12)
    return _placed(ball, np.eye(3), centre, label)


def sim_scene(
    environment: str,
    sim: Mapping[str, Any],
    mesh: F64,
    faces: NDArray[np.int64],
    grippers: tuple[F64, F64],
    bodies: Mapping[str, F64],
) -> list[Body]:
    """The bodies a camera sees in a simulated episode at one observation.

    ``mesh`` (V, 3) are the cloth's vertices and ``faces`` its triangles; ``grippers`` the
    positions of A and B; ``bodies`` the positions of the tracked bodies (lift: ``sphere``).
    ``sim`` is the episode's simulator config (``config["sim"]``): the jaws hold the whole
    cloth width along x; lift adds the table and the sphere, bandage the cylinder (the arm).
    """
    a, b = grippers
    width = float(sim["width"])
    out = [Body(np.asarray(mesh, np.float64), faces, CLOTH)]
    for g, other in ((a, b), (b, a)):
        out.extend(gripper_bodies(g, gripper_rotation(g, other, (1.0, 0.0, 0.0)), width))
    if environment == "lift":
        top, length = float(sim["table_height"]), float(sim["length"])
        out.append(box((-width, -length, top - 0.05), (width, length, top), np.eye(4), TABLE))
        if "sphere" in bodies:
            out.append(sphere(float(sim["sphere_radius"]), bodies["sphere"], SPHERE))
    elif environment == "bandage":
        r, length = float(sim["cylinder_radius"]), float(sim["cylinder_length"])
        out.append(cylinder_x(r, length, (0.0, 0.0, float(sim["cylinder_height"])), ARM))
    return out


def pixel_rays(camera: DepthCamera, roi: tuple[int, int, int, int] | None = None) -> F32:
    """The (h * w, 3) ray directions of the pixels of ``roi`` (u0, v0, w, h; default: the whole
    image), row by row, in the optical frame with z = 1 (so a ray's t is the pixel's depth)."""
    u0, v0, w, h = roi or (0, 0, camera.width, camera.height)
    f, cu, cv = camera.focal, (camera.width - 1) / 2, (camera.height - 1) / 2
    gu, gv = np.meshgrid(np.arange(u0, u0 + w), np.arange(v0, v0 + h))
    rays = np.stack([(gu.ravel() - cu) / f, (gv.ravel() - cv) / f, np.ones(gu.size)], axis=1)
    return rays.astype(np.float32)


@dataclass(frozen=True, eq=False)
class CameraView:
    """A camera placed in the world: its figures, its pose (4x4 world <- optical) and the
    region of interest it streams (u0, v0, width, height; None: the whole image)."""

    camera: DepthCamera
    pose: F64
    roi: tuple[int, int, int, int] | None = None

    @classmethod
    def looking_at(
        cls,
        camera: DepthCamera,
        target: ArrayLike,
        roi: tuple[int, int, int, int] | None = None,
    ) -> CameraView:
        """``camera`` at its offset from ``target``, looking at it (see :func:`look_at`)."""
        tgt = np.asarray(target, np.float64)
        return cls(camera, look_at(tgt + np.asarray(camera.offset), tgt), roi)

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of the streamed image."""
        _, _, w, h = self.roi or (0, 0, self.camera.width, self.camera.height)
        return h, w

    @functools.cached_property
    def rays(self) -> F32:
        """The pixels' ray directions in the optical frame, z = 1 (:func:`pixel_rays`)."""
        return pixel_rays(self.camera, self.roi)

    @functools.cached_property
    def directions(self) -> F32:
        """The same rays in the world frame (computed once per view)."""
        return (self.rays.astype(np.float64) @ self.pose[:3, :3].T).astype(np.float32)


def _cast(scene: Any, origin: F64, directions: F32) -> tuple[F32, NDArray[np.uint32]]:
    """Cast rays from ``origin`` along ``directions``: t (inf: no hit) and geometry ids."""
    import open3d as o3d

    rays = np.empty((len(directions), 6), np.float32)
    rays[:, :3], rays[:, 3:] = origin, directions
    hit = scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=1)
    return hit["t_hit"].numpy(), hit["geometry_ids"].numpy()


def render(view: CameraView, bodies: Sequence[Body], rng: np.random.Generator) -> Frame:
    """Render ``bodies`` through ``view``.

    The draws, in this order, are the same whatever the camera's figures (a figure of 0 only
    scales them away): the depth noise of every pixel (float32), then one uniform number a
    pixel for the dropouts and one for the depth edges.
    """
    import open3d as o3d

    cam = view.camera
    scene = o3d.t.geometry.RaycastingScene()
    labels = np.full(len(bodies) + 1, NOTHING, np.int64)
    arrays = []  # alive as long as the scene: the tensors share their memory
    for i, b in enumerate(bodies):
        arrays += [
            np.ascontiguousarray(b.vertices, np.float32),
            np.ascontiguousarray(b.faces, np.uint32),
        ]
        scene.add_triangles(
            o3d.core.Tensor.from_numpy(arrays[-2]), o3d.core.Tensor.from_numpy(arrays[-1])
        )
        labels[i] = b.label  # geometry ids count from 0; the last entry stands for a miss
    h, w = view.shape
    origin = view.pose[:3, 3]
    depth, gid = _cast(scene, origin, view.directions)
    hit = np.isfinite(depth)
    label = labels[np.where(hit, gid, len(bodies)).astype(np.int64)]
    n = len(depth)
    sigma = (cam.depth_noise_at_1m * np.square(np.where(hit, depth, 0))).astype(np.float32)
    noisy = depth + rng.standard_normal(n, dtype=np.float32) * sigma
    lost = ~hit | (rng.random(n, dtype=np.float32) < cam.dropout)
    grid, edge = depth.reshape(h, w), np.zeros((h, w), np.bool_)
    with np.errstate(invalid="ignore"):  # inf - inf: two pixels that see nothing
        jump_u = np.abs(np.diff(grid, axis=1)) > cam.edge_jump
        jump_v = np.abs(np.diff(grid, axis=0)) > cam.edge_jump
    edge[:, 1:] |= jump_u
    edge[:, :-1] |= jump_u
    edge[1:, :] |= jump_v
    edge[:-1, :] |= jump_v
    lost |= edge.ravel() & (rng.random(n, dtype=np.float32) < cam.edge_dropout)
    if cam.baseline > 0 and hit.any():
        # The second imager, `baseline` along the image's +x, must see each point too.
        idx = np.flatnonzero(hit)
        second = origin + cam.baseline * view.pose[:3, 0]
        point = origin + depth[idx, None].astype(np.float64) * view.directions[idx]
        t2, _ = _cast(scene, second, (point - second).astype(np.float32))
        lost[idx[t2 < 1.0 - _SHADOW_TOLERANCE]] = True
    points = view.rays * noisy[:, None]
    points[lost] = np.nan
    return Frame(points.reshape(h, w, 3), label.reshape(h, w), depth.reshape(h, w))


def points_in_world(frame: Frame, pose: F64, only: int | None = None) -> F32:
    """The finite points of ``frame`` in the world frame, (P, 3) float32, pixel order; with
    ``only``, those of the body with that label alone."""
    pts = frame.points.reshape(-1, 3)
    keep = np.isfinite(pts).all(axis=1)
    if only is not None:
        keep &= frame.labels.reshape(-1) == only
    return (pts[keep].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32)
