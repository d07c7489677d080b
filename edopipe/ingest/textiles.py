"""The analytic physics of the sample recordings (:mod:`edopipe.ingest.synthetic`): the rig's
geometry, the textiles of a set, the grippers' motion and the cloth's shape in the pull and the
bandage.

Physics (analytic): a 0.2 m x 0.2 m cloth held along two edges by 0.18 m jaws, stiffness
k [N per unit strain; 10..46 as the paper grid] and bending b [0.01..5.01]. Pull (4 s):
the separation grows from 0.196 m by 2 cm; tension = k x strain past the 0.2 m rest
length; the mid-span sag shrinks with tension, its profile a cable's when limp, a clamped
beam's when stiff. Bandage: a forearm (radius 4 cm along x, top at 0.34 m) under the
cloth; at force F the cloth of length 0.2 (1 + (F + 0.08) / k) runs taut from each gripper
(|y| = 7.5 cm) over an arc of radius 4 cm + 4 mm x b on the arm's top, so the grippers
sink by about F / k and a cloth that bends less easily drapes wider.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

JAW_WIDTH, JAW_AXIS = 0.18, "x"  # m of each cloth edge held; the jaws run along base_link x
PULL_Z, PULL_S0 = 0.42, 0.196  # m: gripper height and initial separation in the pull
ARM_R, ARM_Z, ARM_X = 0.04, 0.30, (0.28, 0.82)  # m: forearm radius, axis height, x extent
CLOTH = 0.2  # m: square cloth, rest length from jaw to jaw and width along the jaw
X_C = 0.55  # m: the cloth's centre, in front of the robot
BANDAGE_Y = 0.075  # m: |y| of each gripper in the bandage
TENSION0 = 0.08  # N: pretension of a held cloth
_MATERIALS = (
    ("cotton", "woven", (196, 62, 58)), ("wool", "knitted", (88, 108, 168)),
    ("polyester", "woven", (62, 148, 92)), ("linen", "woven", (212, 200, 168)),
    ("viscose", "knitted", (168, 92, 158)), ("silk", "woven", (228, 206, 118)),
    ("nylon", "knitted", (72, 74, 84)), ("denim", "woven", (52, 82, 128)),
    ("elastane blend", "knitted", (228, 128, 62)), ("acrylic", "knitted", (118, 186, 198)),
)  # fmt: skip
F64 = NDArray[np.float64]
MIRROR = np.array([1.0, -1.0, 1.0])  # gripper B mirrors gripper A across y = 0


@dataclass(frozen=True)
class Textile:
    """One textile of a set; ``elastic_stiffness`` in N per unit strain, bending 0.01..5.01."""

    sample_id: str
    material: str
    construction: str
    elastic_stiffness: float
    bending: float
    mass: float  # kg
    colour: tuple[int, int, int]
    labelled: bool  # the manifest gives its physical properties


@dataclass(frozen=True)
class RealSpec:
    """What :func:`write_real_samples` writes; ``points``: the pulled cloth's points per cloud."""

    textiles: int = 4
    seed: int = 0
    levels: int = 30
    level_seconds: float = 0.5
    max_force: float = 1.0  # N, per gripper
    pull_seconds: float = 4.0
    pull_distance: float = 0.02  # m, growth of the grippers' separation
    cloud_hz: float = 10.0
    wrench_hz: float = 500.0
    tf_hz: float = 100.0
    command_hz: float = 20.0
    points: int = 9000
    storage: str = "mcap"  # or "sqlite3"
    compress: bool = True  # zstd MCAP chunks, as rosbag2's MCAP storage writes by default
    without_properties: tuple[str, ...] | None = None  # None: the last textile
    wrench_topics: tuple[str, str] = ("/ft_a/wrench", "/ft_b/wrench")  # of gripper A and B
    # the draws of the depth camera and the F/T sensors; None: ``seed``. Another value records
    # the same textiles, motions and stamps again through independent sensor noise.
    sensor_seed: int | None = None

    @property
    def sensors(self) -> int:
        """The seed of the sensor streams (:func:`edopipe.sim.sensors.stream_rng`)."""
        return self.seed if self.sensor_seed is None else self.sensor_seed


_HEADER = re.compile(
    r"# (?P<n>\d+) textiles from edopipe\.ingest\.synthetic\.write_real_samples, "
    r"seed (?P<seed>\d+)(?:, spec (?P<spec>\{.*\}))?:$"
)


def spec_header(spec: RealSpec) -> str:
    """The first line of a sample set's manifest: the size and seed it was written with, and
    every other field of ``spec`` that is not the default (as JSON), so that
    :func:`spec_of_header` can write the same set again."""
    changed = {
        f.name: getattr(spec, f.name)
        for f in fields(RealSpec)
        if f.name not in ("textiles", "seed") and getattr(spec, f.name) != f.default
    }
    extra = f", spec {json.dumps(changed, sort_keys=True)}" if changed else ""
    return (
        f"# {spec.textiles} textiles from edopipe.ingest.synthetic.write_real_samples, "
        f"seed {spec.seed}{extra}:"
    )


def spec_of_header(line: str) -> RealSpec | None:
    """The :class:`RealSpec` a manifest's first line names (:func:`spec_header`), or None where
    the line is not such a header (a lab's own manifest) or names fields this code lacks."""
    match = _HEADER.match(line.rstrip("\n"))
    if match is None:
        return None
    try:
        given = json.loads(match.group("spec") or "{}")
    except json.JSONDecodeError:
        return None
    known = {f.name for f in fields(RealSpec)}
    if not isinstance(given, dict) or not set(given) <= known:
        return None
    tuples = {k: tuple(v) for k, v in given.items() if isinstance(v, list)}
    values = {
        **given,
        **tuples,
        "textiles": int(match.group("n")),
        "seed": int(match.group("seed")),
    }
    return RealSpec(**values)


SMALL = {"points": 2000, "level_seconds": 0.2, "pull_seconds": 3.5}
"""What ``small=True`` changes in a :class:`RealSpec`: 5 textiles are written in seconds."""


@dataclass(frozen=True, eq=False)
class Motion:
    """Gripper A's jaw centre (n, 3), cloth tension [N], the cloth's pull on A (n, 3), shape.

    Gripper B and its pull mirror A's across y = 0 (:data:`MIRROR`).
    """

    ga: F64
    tension: F64
    dir_a: F64
    shape: F64  # pull: mid-span sag [m]; bandage: angle of the arc's ends [rad]
    radius: float = 0.0  # bandage: radius and centre height of the arc over the arm [m]
    centre_z: float = 0.0


def unit(v: F64) -> F64:
    """``v`` scaled to unit length along its last axis."""
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def textiles_of(spec: RealSpec) -> tuple[Textile, ...]:
    """The set's textiles: distinct stiffness and bending from the paper grid, seeded."""
    rng = np.random.default_rng([spec.seed, 7919])
    stiffness = 10.0 + 3.0 * rng.permutation(13)  # the paper grid: 10 .. 46, step 3
    bending = 0.01 + 0.5 * rng.integers(0, 11, spec.textiles)  # 0.01 .. 5.01, step 0.5
    kinds = rng.permutation(len(_MATERIALS))
    ids = [f"t{i + 1:02d}" for i in range(spec.textiles)]
    unlabelled = set(ids[-1:] if spec.without_properties is None else spec.without_properties)
    out = []
    for i, sid in enumerate(ids):
        material, construction, colour = _MATERIALS[int(kinds[i % len(kinds)])]
        k, b = float(stiffness[i % 13]), round(float(bending[i]), 2)
        mass = round(float(rng.uniform(0.004, 0.010)), 4)
        out.append(Textile(sid, material, construction, k, b, mass, colour, sid not in unlabelled))
    return tuple(out)


def pull_motion(tex: Textile, spec: RealSpec, t: F64) -> Motion:
    """The separation ramps up smoothly; tension = stiffness x strain past the rest length."""
    x = np.clip((t - 0.5) / max(0.5, spec.pull_seconds - 1.0), 0.0, 1.0)
    s = PULL_S0 + spec.pull_distance * x * x * (3 - 2 * x)
    strain = 0.004 * np.logaddexp(0.0, (s / CLOTH - 1.0) / 0.004)  # a soft onset at 0.2 m
    tension = tex.elastic_stiffness * strain + TENSION0
    sag = (0.012 + 0.02 / (1.0 + tex.bending)) / (1.0 + tension / 0.4)
    slope = 4 * sag / s / (1.0 + tex.bending)  # a cable's ends when limp, a beam's when stiff
    one = np.ones(len(t))
    ga = np.stack([X_C * one, s / 2, PULL_Z * one], axis=1)
    dir_a = unit(np.stack([0 * one, -one, -slope], axis=1))
    return Motion(ga, tension, dir_a, sag)


def drape(length: F64, r: float, zc: float) -> tuple[F64, F64]:
    """Gripper height and arc end angle at which taut cloth of ``length`` wraps the arm."""

    def path(zg: F64) -> tuple[F64, F64]:
        d = np.hypot(BANDAGE_Y, zg - zc)
        theta = np.minimum(np.arctan2(zg - zc, BANDAGE_Y) + np.arccos(r / d), np.pi / 2)
        return 2 * np.sqrt(d * d - r * r) + r * (np.pi - 2 * theta), theta

    lo, hi = np.full(len(length), zc - 0.3), np.full(len(length), zc + 0.05)
    for _ in range(48):  # bisection: the path shortens as the grippers rise
        mid = 0.5 * (lo + hi)
        longer = path(mid)[0] > length
        lo, hi = np.where(longer, mid, lo), np.where(longer, hi, mid)
    return 0.5 * (lo + hi), path(0.5 * (lo + hi))[1]


def level_of(spec: RealSpec, t: F64) -> tuple[F64, NDArray[np.int64]]:
    """The commanded levels (0 .. max_force, fixed step) and the one in force at ``t``."""
    j = np.clip(np.floor(t / spec.level_seconds), 0, spec.levels - 1).astype(np.int64)
    return np.linspace(0.0, spec.max_force, spec.levels), j


def bandage_motion(tex: Textile, spec: RealSpec, t: F64) -> Motion:
    """Each level pulls both grippers down; strain = tension / stiffness sets the drape."""
    f, j = level_of(spec, t)
    tau = min(0.06, spec.level_seconds / 6)  # the force loop settles well within a level
    force = f[j] + (f[np.maximum(j - 1, 0)] - f[j]) * np.exp(-(t - j * spec.level_seconds) / tau)
    tension = force + TENSION0
    r = ARM_R + 0.004 * tex.bending  # a stiffer cloth bends wider, off the arm's sides
    zc = ARM_Z + ARM_R - r  # and still touches the arm's top
    zg, theta = drape(CLOTH * (1.0 + tension / tex.elastic_stiffness), r, zc)
    one = np.ones(len(t))
    ga = np.stack([X_C * one, BANDAGE_Y * one, zg], axis=1)
    dir_a = unit(
        np.stack([0 * one, r * np.cos(theta), zc + r * np.sin(theta)], axis=1) - ga * [0, 1, 1]
    )
    return Motion(ga, tension, dir_a, theta, r, zc)


def cloth_points(env: str, tex: Textile, m: Motion, i: int, n: int, phase: float) -> F64:
    """(n * n, 3) points of the cloth at motion sample ``i``, on a regular material grid."""
    u, v = np.linspace(0.0, 1.0, n)[:, None], np.linspace(0.0, 1.0, n)[None, :]
    x = X_C + (v - 0.5) * CLOTH + 0 * u
    amp = 0.0006 / (1.0 + float(m.tension[i]))  # slight ripples that tension smooths out
    ripple = amp * (0.5 + 0.5 * np.sin(2 * np.pi * (2.3 * u + 1.7 * v) + phase))
    ya, zg = float(m.ga[i, 1]), float(m.ga[i, 2])
    if env == "pull":
        a = tex.bending / (1.0 + tex.bending)
        shape = (1 - a) * 4 * u * (1 - u) + a * 16 * (u * (1 - u)) ** 2
        loose = np.maximum(np.abs(x - X_C) - JAW_WIDTH / 2, 0.0)  # corners beyond the jaws
        y = ya * (1 - 2 * u) + 0 * v
        z = zg - float(m.shape[i]) * shape - 0.3 * loose * (0.5 + 0.5 * np.sin(np.pi * u))
    else:  # straight from gripper A to the arm, an arc over its top, straight down to B
        r, zc, th = m.radius, m.centre_z, float(m.shape[i])
        py, pz = r * math.cos(th), zc + r * math.sin(th)
        seg, arc = math.hypot(ya - py, zg - pz), r * (math.pi - 2 * th)
        s = u * (2 * seg + arc) + 0 * v
        q1, q3 = np.clip(s / seg, 0, 1), np.clip((s - seg - arc) / seg, 0, 1)
        phi = th + np.clip(s - seg, 0, arc) / r
        first, last = s < seg, s > seg + arc
        y = np.where(
            first, ya + (py - ya) * q1, np.where(last, (py - ya) * q3 - py, r * np.cos(phi))
        )
        z = np.where(
            first, zg + (pz - zg) * q1, np.where(last, pz + (zg - pz) * q3, zc + r * np.sin(phi))
        )
    return np.stack([x, y, z + ripple], axis=-1).reshape(-1, 3)
