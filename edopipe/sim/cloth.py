"""Cloth meshes, pybullet scenes and gantry grippers.

The cloth is a rows x cols grid in the xy plane, written as a Wavefront .obj with alternating
diagonals (one diagonal direction everywhere makes a pull push sideways). Node ``r * cols + c``
is row ``r`` (along y, row 0 on gripper A's edge at -length/2) and column ``c`` (along x); the
simulation mesh keeps the .obj vertex order.

Each gripper is a gantry: a fixed-base multibody with three prismatic links (x, y, z) and no
collision shapes; the cloth's edge nodes are anchored to the last link. Its wrench is read
from the joints (:func:`gantry_wrench`): the x force is the x motor's force and the rest of the
wrench is the reaction of the base on the chain (joint 0), less the links' weight, plus their
momentum change, moved to the gripper point. In the pybullet version pinned here the
reactions reported at the later joints of the chain carry only a share of the anchor load, so
joint 0 is the one that sees all of it. Displacement control is POSITION_CONTROL on all three
joints; force control (bandage) switches the z joint's velocity motor off and applies, before
every step (pybullet clears joint torques after each), TORQUE_CONTROL with the pull, the tip
link's weight and a damping term that vanishes at rest.

The bandage scene (:attr:`Obstacle.CYLINDER`) also holds a thin static support plate above
the cylinder, ``SUPPORT_GAP`` radii clear of it: the cloth starts flat on it, the gripped
edges level with the resting cloth (one collision margin above the plate), so the cloth sits
clear of the arm with no spring stretched until :meth:`Scene.remove_support`.

Everything public takes and returns unscaled SI units; :class:`Scene` converts to the scaled
pybullet world (see :mod:`edopipe.sim.grid`).
"""

from __future__ import annotations

import contextlib
import tempfile
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edopipe.errors import SimulationError
from edopipe.sim.grid import Sample, SimConfig


class Obstacle(StrEnum):
    """Rigid bodies a scene can hold."""

    NONE = "none"
    TABLE_SPHERE = "table_sphere"
    CYLINDER = "cylinder"  # the arm, with a removable support above it (see Scene.support_top)


SUPPORT_GAP = 0.25
"""Gap between the cylinder's top and the bandage support's underside, in cylinder radii."""


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangulated rows x cols grid: vertices (V, 3) in metres and faces (F, 3) indices."""

    rows: int
    cols: int
    vertices: NDArray[np.float64]
    faces: NDArray[np.int64]

    @property
    def edges(self) -> NDArray[np.uint32]:
        """The mesh's edges (E, 2), each once as (low, high) vertex index, sorted."""
        pairs = np.concatenate(
            [self.faces[:, [0, 1]], self.faces[:, [1, 2]], self.faces[:, [2, 0]]]
        )
        return np.unique(np.sort(pairs, axis=1), axis=0).astype(np.uint32)

    @property
    def edge_a(self) -> NDArray[np.int64]:
        """Node indices of row 0, the edge gripper A holds."""
        return np.arange(self.cols, dtype=np.int64)

    @property
    def edge_b(self) -> NDArray[np.int64]:
        """Node indices of the last row, the edge gripper B holds."""
        return np.arange((self.rows - 1) * self.cols, self.rows * self.cols, dtype=np.int64)


def grid_mesh(rows: int, cols: int, width: float, length: float) -> Mesh:
    """A flat grid mesh centred on the origin, with alternating diagonals."""
    if rows < 2 or cols < 2:
        raise SimulationError(f"A cloth mesh needs at least 2 x 2 nodes, not {rows} x {cols}.")
    xs = np.linspace(-width / 2, width / 2, cols)
    ys = np.linspace(-length / 2, length / 2, rows)
    gx, gy = np.meshgrid(xs, ys)
    vertices = np.stack([gx.ravel(), gy.ravel(), np.zeros(rows * cols)], axis=1)
    faces = []
    for r in range(rows - 1):
        for c in range(cols - 1):
            a = r * cols + c
            b, d = a + 1, a + cols
            e = d + 1
            if (r + c) % 2 == 0:  # diagonal a-e
                faces += [(a, b, e), (a, e, d)]
            else:  # diagonal b-d
                faces += [(a, b, d), (b, e, d)]
    return Mesh(rows, cols, vertices, np.array(faces, dtype=np.int64))


def write_obj(mesh: Mesh, path: Path) -> Path:
    """Write the mesh as a Wavefront .obj (1-based faces); returns the path."""
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in mesh.vertices.tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces.tolist()]
    path.write_text("\n".join(lines) + "\n", encoding="ascii")
    return path


def _pb() -> Any:
    import pybullet

    return pybullet


@dataclass(frozen=True)
class GripperReading:
    """A gripper's position [m] and the wrench the cloth exerts on it [N, N m], world axes."""

    position: NDArray[np.float64]
    force: NDArray[np.float64]
    torque: NDArray[np.float64]


class Gantry:
    """A gripper: a fixed-base chain of three prismatic joints (x, y, z) holding a cloth edge."""

    LINKS = 3

    def __init__(self, scene: Scene, base: NDArray[np.float64]) -> None:
        p, cid, s = scene.p, scene.client, scene.config.scale
        self._scene = scene
        self.base = np.asarray(base, np.float64)  # unscaled
        m = scene.config.gripper_link_mass
        n = self.LINKS
        self.body = int(
            p.createMultiBody(
                baseMass=0,
                basePosition=(self.base * s).tolist(),
                linkMasses=[m] * n,
                linkCollisionShapeIndices=[-1] * n,
                linkVisualShapeIndices=[-1] * n,
                linkPositions=[[0, 0, 0]] * n,
                linkOrientations=[[0, 0, 0, 1]] * n,
                linkInertialFramePositions=[[0, 0, 0]] * n,
                linkInertialFrameOrientations=[[0, 0, 0, 1]] * n,
                linkParentIndices=[0, 1, 2],
                linkJointTypes=[p.JOINT_PRISMATIC] * n,
                linkJointAxis=[[1, 0, 0], [0, 1, 0], [0, 0, 1]],
                physicsClientId=cid,
            )
        )
        for j in range(n):
            p.enableJointForceTorqueSensor(self.body, j, 1, physicsClientId=cid)
        self._max_force = scene.config.gripper_max_force * s
        self._z_force: float | None = None
        self._g = scene.config.gravity * s
        self._gains = [scene.config.gripper_position_gain] * n
        self._vel: tuple[float, ...] = (0.0, 0.0, 0.0)
        self._raw: tuple[float, ...] = ()
        self.update()

    @property
    def tip_link(self) -> int:
        """Index of the link the cloth is anchored to."""
        return self.LINKS - 1

    def hold(self, offset: NDArray[np.float64] | list[float]) -> None:
        """Position-control all joints to ``offset`` [m] from the base."""
        p, cid, s = self._scene.p, self._scene.client, self._scene.config.scale
        target = (np.asarray(offset, np.float64) * s).tolist()
        if self._z_force is not None:
            p.setJointMotorControlArray(
                self.body, [0, 1], p.POSITION_CONTROL, targetPositions=target[:2],
                forces=[self._max_force] * 2, positionGains=self._gains[:2], physicsClientId=cid,
            )  # fmt: skip
        else:
            p.setJointMotorControlArray(
                self.body, [0, 1, 2], p.POSITION_CONTROL, targetPositions=target,
                forces=[self._max_force] * 3, positionGains=self._gains, physicsClientId=cid,
            )  # fmt: skip

    def pull_down(self, force: float) -> None:
        """Force-control the z joint from the next step on: pull down with ``force`` [N]."""
        p, cid = self._scene.p, self._scene.client
        if self._z_force is None:
            # The default velocity motor would hold the joint: switch it off first.
            p.setJointMotorControl2(self.body, 2, p.VELOCITY_CONTROL, force=0, physicsClientId=cid)
        self._z_force = float(force)

    @property
    def force_controlled(self) -> bool:
        """True once :meth:`pull_down` put the z joint under force control."""
        return self._z_force is not None

    def before_step(self) -> None:
        """Apply the z force for the coming step (pybullet clears joint torques every step)."""
        if self._z_force is None:
            return
        p, cid, c = self._scene.p, self._scene.client, self._scene.config
        # Link weight compensated; the damping term (zero at rest) stands for a force
        # controller's damping. A damping coefficient in N s/m is the same in the scaled world.
        weight = c.gripper_link_mass * self._g
        torque = weight - self._z_force * c.scale - c.gripper_force_damping * self._vel[2]
        p.setJointMotorControl2(self.body, 2, p.TORQUE_CONTROL, force=torque, physicsClientId=cid)

    def update(self) -> None:
        """Read the joints after a step; called by :meth:`Scene.step` so accelerations are known."""
        p, cid = self._scene.p, self._scene.client
        st = p.getJointStates(self.body, [0, 1, 2], physicsClientId=cid)
        v = (st[0][1], st[1][1], st[2][1])
        rate = self._scene.config.rate_hz
        r = st[0][2]
        # q (3), x motor force, joint 0 reaction (6), acceleration (3): see gantry_wrench
        self._raw = (
            st[0][0], st[1][0], st[2][0], st[0][3], *r,
            (v[0] - self._vel[0]) * rate, (v[1] - self._vel[1]) * rate,
            (v[2] - self._vel[2]) * rate,
        )  # fmt: skip
        self._vel = v

    def raw(self) -> tuple[float, ...]:
        """The joint readings after the last step, for :func:`gantry_wrench`."""
        return self._raw

    def read(self) -> GripperReading:
        """Position and cloth wrench after the last step, unscaled, world axes, about the tip."""
        pos, force, torque = gantry_wrench(np.array([self._raw]), self.base, self._scene.config)
        return GripperReading(position=pos[0], force=force[0], torque=torque[0])


RAW_FIELDS = 13
"""Columns of a gantry's raw reading: q (3), x motor force, joint-0 reaction (6), accel (3)."""


def gantry_wrench(
    raw: NDArray[np.float64], base: NDArray[np.float64], config: SimConfig
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Positions [m], cloth forces [N] and torques [N m] from raw gantry readings (M, 13).

    The chain's balance gives the force the cloth exerts on the tip: minus the base's force on
    the chain (x from the x motor, which the reaction leaves out), minus the links' weight,
    plus their momentum change (x moves 3 links, y the last 2, z the last one). The torque is
    taken about the tip (link 2's origin, base + q); the reaction moment is about link 0's
    origin, base + (q0, 0, 0)."""
    raw = np.asarray(raw, np.float64).reshape(-1, RAW_FIELDS)
    s, m = config.scale, config.gripper_link_mass
    g = config.gravity * s
    q = raw[:, 0:3]
    r_force = np.stack([raw[:, 3], raw[:, 5], raw[:, 6]], axis=1)
    r_moment = raw[:, 7:10]
    accel = raw[:, 10:13]
    weight = np.array([0.0, 0.0, -m * g])
    force = -r_force - 3 * weight + m * np.array([3.0, 2.0, 1.0]) * accel
    zeros = np.zeros(len(raw))
    to_link0 = -np.stack([zeros, q[:, 1], q[:, 2]], axis=1)  # tip -> link 0
    to_link1 = -np.stack([zeros, zeros, q[:, 2]], axis=1)  # tip -> link 1
    moment = -(r_moment + np.cross(to_link0, r_force))
    moment -= np.cross(to_link0, weight) + np.cross(to_link1, weight)
    return base + q / s, force / s, moment / s**2


class Scene:
    """One pybullet world (its own DIRECT client) with a cloth, two gantries and obstacles."""

    def __init__(self, config: SimConfig, sample: Sample, obstacle: Obstacle) -> None:
        self.p = _pb()
        self.config = config
        self.sample = sample
        self.obstacle = obstacle
        self.client = int(self.p.connect(self.p.DIRECT))
        self.sphere: int | None = None
        self.support: int | None = None
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    # geometry, unscaled ---------------------------------------------------------------
    @property
    def cloth_height(self) -> float:
        """Initial height of the flat cloth [m]."""
        c = self.config
        if self.obstacle is Obstacle.TABLE_SPHERE:
            return c.table_height + 2 * c.collision_margin
        if self.obstacle is Obstacle.CYLINDER:
            # One margin: where the cloth rests on the support, so the held edges and the
            # resting cloth lie level and no spring is stretched (none of the stiffness shows).
            return self.support_top + c.collision_margin
        return c.pull_height

    @property
    def support_half_thickness(self) -> float:
        """Half the thickness of the bandage support plate [m] (one collision margin)."""
        return self.config.collision_margin

    @property
    def support_top(self) -> float:
        """Height of the top of the bandage support [m]: the cloth lies flat on it, clear of
        the cylinder, until :meth:`remove_support` (bandage only)."""
        c = self.config
        return (
            c.cylinder_height
            + c.cylinder_radius * (1 + SUPPORT_GAP)
            + 2 * self.support_half_thickness
        )

    @property
    def sphere_start(self) -> NDArray[np.float64]:
        """Initial centre of the sphere [m] (lift only)."""
        c = self.config
        return np.array([0.0, 0.0, self.cloth_height + c.sphere_radius + 2 * c.collision_margin])

    def _build(self) -> None:
        """The world, in a fixed order (pybullet's body ids follow it): gravity and time step,
        the cloth, the environment's obstacles, then the grippers holding both edges."""
        p, cid, c = self.p, self.client, self.config
        s = c.scale
        p.resetSimulation(p.RESET_USE_DEFORMABLE_WORLD, physicsClientId=cid)
        p.setGravity(0, 0, -c.gravity * s, physicsClientId=cid)
        p.setTimeStep(c.dt, physicsClientId=cid)
        self.mesh = grid_mesh(c.rows, c.cols, c.width, c.length)
        z0 = self.cloth_height
        self._load_cloth(z0)
        if self.obstacle is Obstacle.TABLE_SPHERE:
            self._add_table_and_sphere()
        elif self.obstacle is Obstacle.CYLINDER:
            self._add_cylinder_and_support()
        self.grippers = (
            Gantry(self, np.array([0.0, -c.length / 2, z0])),
            Gantry(self, np.array([0.0, c.length / 2, z0])),
        )
        for gantry, edge in zip(self.grippers, (self.mesh.edge_a, self.mesh.edge_b), strict=True):
            for v in edge.tolist():
                p.createSoftBodyAnchor(
                    self.cloth, v, gantry.body, gantry.tip_link, physicsClientId=cid
                )
            gantry.hold([0.0, 0.0, 0.0])

    def _load_cloth(self, z0: float) -> None:
        """The mass-spring cloth of the sample's stiffnesses, its mesh checked."""
        p, cid, c = self.p, self.client, self.config
        s = c.scale
        with tempfile.TemporaryDirectory(prefix="edopipe-cloth-") as tmp:
            obj = write_obj(self.mesh, Path(tmp) / "cloth.obj")
            self.cloth = int(
                p.loadSoftBody(
                    str(obj),
                    basePosition=[0, 0, z0 * s],
                    scale=s,
                    mass=c.mass,
                    useNeoHookean=0,
                    useMassSpring=1,
                    useBendingSprings=1,
                    springElasticStiffness=self.sample.elastic_stiffness,
                    springBendingStiffness=self.sample.bending_stiffness,
                    springDampingStiffness=c.damping,
                    springDampingAllDirections=1,
                    useSelfCollision=0,
                    frictionCoeff=c.friction,
                    useFaceContact=int(c.face_contact),
                    collisionMargin=c.collision_margin * s,
                    physicsClientId=cid,
                )
            )
        if self.cloth < 0:
            raise SimulationError(
                f"pybullet could not load the cloth of sample {self.sample.sample_id}; "
                "check the mesh size in the grid's [sim] table."
            )
        n_nodes = self.read_nodes().shape[0]
        if n_nodes != c.rows * c.cols:
            raise SimulationError(
                f"The simulation mesh of sample {self.sample.sample_id} has {n_nodes} nodes, "
                f"not {c.rows} x {c.cols}; pybullet merged or split vertices."
            )

    def _add_table_and_sphere(self) -> None:
        """Lift's table and the sphere lying on the cloth."""
        p, cid, c = self.p, self.client, self.config
        s = c.scale
        half = [c.width, c.length, 0.025]
        box = p.createCollisionShape(
            p.GEOM_BOX, halfExtents=[h * s for h in half], physicsClientId=cid
        )
        p.createMultiBody(
            baseMass=0,
            baseCollisionShapeIndex=box,
            basePosition=[0, 0, (c.table_height - half[2]) * s],
            physicsClientId=cid,
        )
        ball = p.createCollisionShape(
            p.GEOM_SPHERE, radius=c.sphere_radius * s, physicsClientId=cid
        )
        self.sphere = int(
            p.createMultiBody(
                baseMass=c.sphere_mass,
                baseCollisionShapeIndex=ball,
                basePosition=(self.sphere_start * s).tolist(),
                physicsClientId=cid,
            )
        )
        p.changeDynamics(self.sphere, -1, lateralFriction=c.friction, physicsClientId=cid)

    def _add_cylinder_and_support(self) -> None:
        """Bandage's cylinder (the limb) and the thin plate above it that holds the cloth."""
        p, cid, c = self.p, self.client, self.config
        s = c.scale
        cyl = p.createCollisionShape(
            p.GEOM_CYLINDER,
            radius=c.cylinder_radius * s,
            height=c.cylinder_length * s,
            physicsClientId=cid,
        )
        p.createMultiBody(
            baseMass=0,
            baseCollisionShapeIndex=cyl,
            basePosition=[0, 0, c.cylinder_height * s],
            baseOrientation=p.getQuaternionFromEuler([0, np.pi / 2, 0]),  # axis along x
            physicsClientId=cid,
        )
        # A thin static plate above the cylinder holds the cloth flat and clear of it
        # (a cloth hung from two edges sags by a stiffness-dependent 5-10 cm).
        half = [c.width, c.length, self.support_half_thickness]
        plate = p.createCollisionShape(
            p.GEOM_BOX, halfExtents=[h * s for h in half], physicsClientId=cid
        )
        self.support = int(
            p.createMultiBody(
                baseMass=0,
                baseCollisionShapeIndex=plate,
                basePosition=[0, 0, (self.support_top - half[2]) * s],
                physicsClientId=cid,
            )
        )

    # stepping and reading ---------------------------------------------------------------
    def step(self, *, read: bool = True) -> None:
        """Advance the world by one time step; ``read=False`` skips reading the joints.

        A skipped read is only safe when the next two steps read again (the acceleration is a
        velocity difference) and no gripper is force-controlled (its damping needs the velocity).
        """
        for g in self.grippers:
            g.before_step()
        self.p.stepSimulation(physicsClientId=self.client)
        if read or any(g.force_controlled for g in self.grippers):
            for g in self.grippers:
                g.update()

    def read_nodes(self) -> NDArray[np.float64]:
        """Positions of the simulation-mesh nodes [m], shape (rows * cols, 3)."""
        _, verts = self.p.getMeshData(
            self.cloth, -1, flags=self.p.MESH_DATA_SIMULATION_MESH, physicsClientId=self.client
        )
        return np.asarray(verts, np.float64) / self.config.scale

    def remove_support(self) -> None:
        """Take the bandage support away: from the next step the cloth can fall onto the arm."""
        if self.support is None:
            raise SimulationError("This scene has no support to remove.")
        self.p.removeBody(self.support, physicsClientId=self.client)
        self.support = None

    def read_sphere(self) -> NDArray[np.float64]:
        """Centre of the sphere [m]."""
        if self.sphere is None:
            raise SimulationError("This scene has no sphere.")
        pos, _ = self.p.getBasePositionAndOrientation(self.sphere, physicsClientId=self.client)
        return np.asarray(pos, np.float64) / self.config.scale

    def check(self, nodes: NDArray[np.float64], when: str) -> None:
        """Raise SimulationError if the cloth holds NaN, flew apart or passed through a body."""
        c, smp = self.config, self.sample
        params = (
            f"elastic_stiffness={smp.elastic_stiffness}, bending_stiffness={smp.bending_stiffness}"
        )
        if not np.isfinite(nodes).all():
            raise SimulationError(
                f"Sample {smp.sample_id} ({params}) became unstable {when}: the cloth has NaN "
                "or infinite node positions. Use a smaller time step (a higher rate_hz) or a "
                "lower stiffness."
            )
        centre = np.array([0.0, 0.0, self.cloth_height])
        limit = c.explode_factor * float(np.hypot(c.width, c.length))
        far = float(np.linalg.norm(nodes - centre, axis=1).max())
        if far > limit:
            raise SimulationError(
                f"Sample {smp.sample_id} ({params}) exploded {when}: a cloth node is {far:.3g} m "
                f"from the scene centre (limit {limit:.3g} m). Use a smaller time step (a higher "
                "rate_hz) or a lower stiffness."
            )
        depth = self.penetration(nodes)
        if depth is not None:
            raise SimulationError(
                f"Sample {smp.sample_id} ({params}): the cloth passed through the "
                f"{depth[0]} {when} (a node is {depth[1]:.3g} m inside it). Increase "
                "collision_margin or scale."
            )

    def penetration(self, nodes: NDArray[np.float64]) -> tuple[str, float] | None:
        """The obstacle and depth [m] if a node is inside one beyond the tolerance, else None."""
        c = self.config
        tol = c.penetration_tolerance
        if self.obstacle is Obstacle.TABLE_SPHERE:
            d = c.table_height - float(nodes[:, 2].min())
            if d > tol * c.sphere_radius:
                return "table", d
            centre = self.read_sphere()
            d = c.table_height + c.sphere_radius * (1 - tol) - float(centre[2])
            if d > 0:
                return "table (the sphere)", d
            dist = np.linalg.norm(nodes - centre, axis=1)
            d = c.sphere_radius - float(dist.min())
            if d > tol * c.sphere_radius:
                return "sphere", d
            # Nodes right under the sphere must stay below its centre, or it fell through.
            under = np.hypot(nodes[:, 0] - centre[0], nodes[:, 1] - centre[1]) < c.sphere_radius / 2
            if under.any():
                d = float(nodes[under, 2].max()) - float(centre[2])
                if d > 0:
                    return "sphere (it is under the cloth)", d
        elif self.obstacle is Obstacle.CYLINDER:
            on = np.abs(nodes[:, 0]) <= c.cylinder_length / 2
            if on.any():
                radial = np.hypot(nodes[on, 1], nodes[on, 2] - c.cylinder_height)
                d = c.cylinder_radius - float(radial.min())
                if d > tol * c.cylinder_radius:
                    return "cylinder", d
            if self.support is not None:
                d = self.support_top - float(nodes[:, 2].min())
                if d > 2 * self.support_half_thickness:
                    return "support", d
        return None

    def close(self) -> None:
        """Disconnect the pybullet client."""
        if self.client >= 0:
            with contextlib.suppress(Exception):
                self.p.disconnect(physicsClientId=self.client)
            self.client = -1

    def __enter__(self) -> Scene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def surface_cloud(
    nodes: NDArray[np.floating[Any]],
    faces: NDArray[np.int64],
    rng: np.random.Generator,
    *,
    points: int,
    noise: float,
    holes: int,
    hole_radius: float,
) -> NDArray[np.float32]:
    """A synthetic depth-sensor cloud of the cloth surface: area-uniform samples, Gaussian
    noise, and ``holes`` missing discs (points within ``hole_radius`` of random surface points)."""
    tri = np.asarray(nodes, np.float64)[faces]  # (F, 3 corners, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = float(area.sum())
    prob = area / total if total > 0 else np.full(len(area), 1.0 / len(area))
    pick = rng.choice(len(faces), size=points, p=prob)
    u, v = rng.random(points), rng.random(points)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[pick]
    pts = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    pts += rng.normal(0.0, noise, size=pts.shape)
    keep = np.ones(points, np.bool_)
    for centre in pts[rng.choice(points, size=min(holes, points), replace=False)]:
        keep &= np.linalg.norm(pts - centre, axis=1) > hole_radius
    return np.ascontiguousarray(pts[keep], np.float32)
