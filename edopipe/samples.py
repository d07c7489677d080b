"""Synthetic sample recordings, shaped like the lab's real ones, for the demo and benchmarks.

A sample is a ROS 2 bag (rosbag2, MCAP or sqlite3 storage) of a cloth held by two grippers:
``/camera/points`` (sensor_msgs/PointCloud2 in the camera frame), ``/ft_a/wrench`` and
``/ft_b/wrench`` (geometry_msgs/WrenchStamped) and ``/tf`` (gripper and camera frames).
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


def _header(ts: Any, t_ns: int, frame: str) -> Any:
    types = ts.types
    stamp = types["builtin_interfaces/msg/Time"](
        sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000
    )
    return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)


def write_sample_bag(path: Path, spec: SampleSpec = SampleSpec()) -> Path:
    """Write a synthetic rosbag2 folder at ``path``; deterministic for a given spec."""
    path = Path(path)
    if path.exists():
        raise OutputExistsError(f"{path} already exists; remove it or choose another path.")
    ts = get_typestore(Stores.ROS2_HUMBLE)
    types = ts.types
    rng = np.random.default_rng(spec.seed)
    plugin = StoragePlugin.MCAP if spec.storage == "mcap" else StoragePlugin.SQLITE3
    t0 = 1_700_000_000_000_000_000
    camera = np.array([0.1, 0.0, 1.2])  # camera above the cloth, looking down
    n_clouds = max(1, round(spec.seconds * spec.cloud_hz))
    n_wrench = max(1, round(spec.seconds * spec.wrench_hz))
    pf = types["sensor_msgs/msg/PointField"]
    fields = [
        pf(name="x", offset=0, datatype=7, count=1),
        pf(name="y", offset=4, datatype=7, count=1),
        pf(name="z", offset=8, datatype=7, count=1),
        pf(name="intensity", offset=12, datatype=7, count=1),
    ]
    with Writer(path, version=9, storage_plugin=plugin) as w:
        c_cloud = w.add_connection("/camera/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        c_wa = w.add_connection("/ft_a/wrench", "geometry_msgs/msg/WrenchStamped", typestore=ts)
        c_wb = w.add_connection("/ft_b/wrench", "geometry_msgs/msg/WrenchStamped", typestore=ts)
        c_tf = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=ts)
        events: list[tuple[int, int, Any]] = []
        for i in range(n_clouds):
            t = t0 + round(i * 1e9 / spec.cloud_hz)
            sag = 0.02 + 0.03 * i / max(1, n_clouds - 1)
            u, v = rng.random(spec.points), rng.random(spec.points)
            pts = cloth_surface(u, v, sag, spec.cloth_size) - camera
            pts += rng.normal(0, 0.002, pts.shape)
            packed = np.empty((spec.points, 4), "<f4")
            packed[:, :3] = pts
            packed[:, 3] = rng.random(spec.points)
            msg = types["sensor_msgs/msg/PointCloud2"](
                header=_header(ts, t, "camera"),
                height=1,
                width=spec.points,
                fields=fields,
                is_bigendian=False,
                point_step=16,
                row_step=16 * spec.points,
                data=np.frombuffer(packed.tobytes(), np.uint8),
                is_dense=True,
            )
            events.append((t, 0, ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2")))
            tfs = []
            for child, pos in (
                ("gripper_a", (0.0, 0.0, 0.5)),
                ("gripper_b", (spec.cloth_size, 0.0, 0.5)),
                ("camera", tuple(camera)),
            ):
                tr = types["geometry_msgs/msg/Transform"](
                    translation=types["geometry_msgs/msg/Vector3"](x=pos[0], y=pos[1], z=pos[2]),
                    rotation=types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                )
                tfs.append(
                    types["geometry_msgs/msg/TransformStamped"](
                        header=_header(ts, t, "world"), child_frame_id=child, transform=tr
                    )
                )
            tf_msg = types["tf2_msgs/msg/TFMessage"](transforms=tfs)
            events.append((t, 3, ts.serialize_cdr(tf_msg, "tf2_msgs/msg/TFMessage")))
        for j in range(n_wrench):
            t = t0 + round(j * 1e9 / spec.wrench_hz)
            pull = 2.0 + 3.0 * j / max(1, n_wrench - 1)
            for cid, sign, frame in ((1, -1.0, "ft_a"), (2, 1.0, "ft_b")):
                f = rng.normal(0, 0.05, 6) + np.array([sign * pull, 0, 1.0, 0, 0, 0])
                vec = types["geometry_msgs/msg/Vector3"]
                wrench = types["geometry_msgs/msg/Wrench"](
                    force=vec(x=f[0], y=f[1], z=f[2]), torque=vec(x=f[3], y=f[4], z=f[5])
                )
                msg = types["geometry_msgs/msg/WrenchStamped"](
                    header=_header(ts, t, frame), wrench=wrench
                )
                events.append((t, cid, ts.serialize_cdr(msg, "geometry_msgs/msg/WrenchStamped")))
        events.sort(key=lambda e: (e[0], e[1]))
        conns = {0: c_cloud, 1: c_wa, 2: c_wb, 3: c_tf}
        for t, cid, payload in events:
            w.write(conns[cid], t, payload)
    return path
