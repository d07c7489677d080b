"""A simple synthetic rosbag2 recording of a cloth held by two grippers, for the benchmarks.

``/camera/points`` (a sagging cloth surface with noise), ``/ft_a/wrench``, ``/ft_b/wrench`` and
``/tf``: sized by :class:`SampleSpec` (300k-point clouds at 30 Hz in ``bench_episodes``), not
realistic. ``edopipe samples real`` (:func:`edopipe.ingest.synthetic.write_real_samples`) writes the
realistic sets users try edopipe with; this file shares its message helpers.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from edopipe.errors import OutputExistsError
from edopipe.ingest.synthetic import _CLOUD, _TF, _WRENCH, _header, _tf_msg


@dataclass(frozen=True)
class SampleSpec:
    """Size and rates of a synthetic recording."""

    seconds: float = 1.0
    cloud_hz: float = 10.0
    wrench_hz: float = 1000.0
    points: int = 20_000
    cloth_size: float = 0.2  # m, gripper to gripper and along the jaw
    seed: int = 0
    storage: str = "mcap"  # or "sqlite3"


def cloth_surface(
    u: NDArray[np.float64], v: NDArray[np.float64], sag: float, size: float
) -> NDArray[np.float64]:
    """Points of a cloth held at x = 0 and x = size, sagging by ``sag`` [m] in the middle."""
    x = u * size
    y = (v - 0.5) * size
    z = 0.5 - sag * np.sin(np.pi * u)
    return np.stack([x, y, z], axis=-1)


def write_sample_bag(path: Path, spec: SampleSpec = SampleSpec()) -> Path:
    """Write a synthetic rosbag2 folder at ``path``; deterministic for a given spec."""
    path = Path(path)
    if path.exists():
        raise OutputExistsError(f"{path} already exists; remove it or choose another path.")
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    rng = np.random.default_rng(spec.seed)
    t0 = 1_700_000_000_000_000_000
    camera = np.array([0.1, 0.0, 1.2])  # camera above the cloth, looking down
    n_clouds = max(1, round(spec.seconds * spec.cloud_hz))
    n_wrench = max(1, round(spec.seconds * spec.wrench_hz))
    pf = T["sensor_msgs/msg/PointField"]
    fields = [pf(name=c, offset=4 * k, datatype=7, count=1) for k, c in enumerate("xyz")]
    fields.append(pf(name="intensity", offset=12, datatype=7, count=1))
    poses = [("gripper_a", (0.0, 0.0, 0.5)), ("gripper_b", (spec.cloth_size, 0.0, 0.5))]
    poses.append(("camera", tuple(camera)))
    events: list[tuple[int, int, Any]] = []
    for i in range(n_clouds):
        t = t0 + round(i * 1e9 / spec.cloud_hz)
        sag = 0.02 + 0.03 * i / max(1, n_clouds - 1)
        u, v = rng.random(spec.points), rng.random(spec.points)
        pts = cloth_surface(u, v, sag, spec.cloth_size) - camera
        packed = np.empty((spec.points, 4), "<f4")
        packed[:, :3] = pts + rng.normal(0, 0.002, pts.shape)
        packed[:, 3] = rng.random(spec.points)
        msg = T[_CLOUD](
            header=_header(ts, t, "camera"), height=1, width=spec.points, fields=fields,
            is_bigendian=False, point_step=16, row_step=16 * spec.points,
            data=np.frombuffer(packed.tobytes(), np.uint8), is_dense=True,
        )  # fmt: skip
        events.append((t, 0, ts.serialize_cdr(msg, _CLOUD)))
        ident = (0.0, 0.0, 0.0, 1.0)
        events.append((t, 3, _tf_msg(ts, t, [("world", c, p, ident) for c, p in poses])))
    vec = T["geometry_msgs/msg/Vector3"]
    for j in range(n_wrench):
        t = t0 + round(j * 1e9 / spec.wrench_hz)
        pull = 2.0 + 3.0 * j / max(1, n_wrench - 1)
        for cid, sign, frame in ((1, -1.0, "ft_a"), (2, 1.0, "ft_b")):
            f = (rng.normal(0, 0.05, 6) + np.array([sign * pull, 0, 1.0, 0, 0, 0])).tolist()
            wrench = T["geometry_msgs/msg/Wrench"](force=vec(*f[:3]), torque=vec(*f[3:]))
            msg = T[_WRENCH](header=_header(ts, t, frame), wrench=wrench)
            events.append((t, cid, ts.serialize_cdr(msg, _WRENCH)))
    events.sort(key=lambda e: (e[0], e[1]))
    plugin = StoragePlugin.MCAP if spec.storage == "mcap" else StoragePlugin.SQLITE3
    topics = (("/camera/points", _CLOUD), ("/ft_a/wrench", _WRENCH), ("/ft_b/wrench", _WRENCH))
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = [w.add_connection(n, kind, typestore=ts) for n, kind in (*topics, ("/tf", _TF))]
        for t, cid, payload in events:
            w.write(conns[cid], t, payload)
    return path
