"""Sample recordings shaped like the lab's real ones, for trying the real path without a robot.

:func:`write_real_samples`, behind ``edopipe samples real DIR``, writes a set of realistic
recordings of several textiles, a pulling exploratory action and a partial bandage each, with
the manifest ``edopipe ingest`` reads; its docstring documents the layout, topics, frames and
the analytic cloth model behind them. Its depth camera and force/torque sensors are the rig's
sensor model (:mod:`edopipe.sim.sensors`, the camera rendered by :mod:`edopipe.sim.depthcam`), the
same one that extract-graphs and smooth-forces put on simulated episodes. (The benchmarks'
simple synthetic bag is ``benchmarks/sample_bag.py``.)
"""

from __future__ import annotations

import math
import os
import re
import shutil
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability
from rosbags.interfaces import QosTime as _QT
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from edopipe.core.series import WrenchSeries
from edopipe.errors import OutputExistsError, UsageError
from edopipe.ingest.textiles import (
    ARM_R,
    ARM_X,
    ARM_Z,
    CLOTH,
    F64,
    JAW_AXIS,
    JAW_WIDTH,
    MIRROR,
    PULL_Z,
    SMALL,
    X_C,
    Motion,
    RealSpec,
    Textile,
    bandage_motion,
    cloth_points,
    level_of,
    pull_motion,
    spec_header,
    textiles_of,
)
from edopipe.sim.cloth import grid_mesh
from edopipe.sim.depthcam import (
    ARM,
    TABLE,
    Body,
    CameraView,
    box,
    cylinder_x,
    gripper_bodies,
    render,
)
from edopipe.sim.depthcam import CLOTH as CLOTH_LABEL
from edopipe.sim.sensors import Preset, add_force_noise, sensor_model, stream_rng


def _header(ts: Any, t_ns: int, frame: str) -> Any:
    types = ts.types
    stamp = types["builtin_interfaces/msg/Time"](
        sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000
    )
    return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)


BASE_STAMP_NS = 1_714_550_400_000_000_000  # 2024-05-01 08:00 UTC: fixed, never the wall clock
IMAGE = (640, 480)  # depth sensor pixels; the camera streams a region of interest of them
CAMERA_TARGET = (0.55, 0.0, 0.36)  # seen from the rig camera's offset: 36 deg from vertical
CLOTH_NODES = 61  # per side of the cloth's triangle mesh, 3.3 mm apart
FT_LEVER = 0.05  # m: the tool point lies this far along +z of its F/T sensor's frame
# Tool frames: x along the jaw, z towards the other gripper (A = left at +y, B = right at -y).
_ROT_A = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
_ROT_B = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
_PALETTE = np.array([(0, 0, 0), (166, 150, 126), (226, 180, 150), (44, 44, 50), (232, 232, 236)])
_POINT = np.dtype(  # PCL's PointXYZRGB: x y z, 4 bytes of padding, rgb, 12 more bytes
    {"names": ["x", "y", "z", "rgb"], "formats": ["<f4", "<f4", "<f4", "<u4"],
     "offsets": [0, 4, 8, 16], "itemsize": 32}
)  # fmt: skip
_FIELDS = (("x", 0), ("y", 4), ("z", 8), ("rgb", 16))  # all FLOAT32 (rgb packed, as PCL does)
_CLOUD, _WRENCH = "sensor_msgs/msg/PointCloud2", "geometry_msgs/msg/WrenchStamped"
_TF, _F64 = "tf2_msgs/msg/TFMessage", "std_msgs/msg/Float64"


@dataclass(frozen=True)
class RealSampleSet:
    """What :func:`write_real_samples` wrote: folders, manifest, textiles, total bytes."""

    root: Path
    manifest: Path
    recordings: tuple[Path, ...]
    textiles: tuple[Textile, ...]
    spec: RealSpec
    bytes: int = 0


@dataclass(frozen=True, eq=False)
class _Camera:
    view: CameraView  # the rig's depth camera, its optical frame in base_link
    link: F64  # 4x4 base_link -> camera_link
    optical_in_link: F64  # 4x4 camera_link -> camera_depth_optical_frame


def _camera(points: int) -> _Camera:
    """The rig's depth camera (:data:`edopipe.sim.sensors.D435`'s figures and pose) streaming a
    region of interest of a 640 x 480 image whose focal length puts about ``points`` pixels on
    the pulled cloth."""
    rig = sensor_model(Preset.RIG).camera
    optical = CameraView.looking_at(rig, CAMERA_TARGET).pose

    def project(p: F64) -> F64:
        q = (p - optical[:3, 3]) @ optical[:3, :3]
        return q[:, :2] / q[:, 2:]

    c = project(np.array([[X_C + a * CLOTH / 2, a * b * CLOTH / 2, PULL_Z] for a in (-1, 1)
                          for b in (-1, 1)]))  # fmt: skip
    (p, q), (r, s) = c[2] - c[0], c[3] - c[1]
    area = 0.5 * abs(float(p * s - q * r))  # of the pulled cloth's image at f = 1
    f = math.sqrt(points / area)
    camera = replace(
        rig, width=IMAGE[0], height=IMAGE[1], hfov_deg=math.degrees(2 * math.atan(IMAGE[0] / 2 / f))
    )
    box = [[X_C + a * 0.108, b * 0.125, z] for a in (-1, 1) for b in (-1, 1) for z in (0.255, 0.43)]
    uv = project(np.array(box)) * camera.focal + (np.array(IMAGE) - 1) / 2
    u0, v0 = (max(0, math.floor(m)) for m in uv.min(axis=0))
    u1, v1 = (min(n - 1, math.ceil(m)) for m, n in zip(uv.max(axis=0), IMAGE, strict=True))
    view = CameraView(camera, optical, (u0, v0, u1 - u0 + 1, v1 - v0 + 1))
    opt = np.eye(4)  # the depth optical frame in camera_link (x forward, z up), 15 mm left
    opt[:3, :3], opt[:3, 3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], (0.0, 0.015, 0.0)
    return _Camera(view, optical @ np.linalg.inv(opt), opt)


def _render(
    cam: _Camera,
    cloth: F64,
    m: Motion,
    i: int,
    arm: bool,
    tex: Textile,
    rng: Any,
    noise: np.random.Generator,
) -> tuple[NDArray[np.float32], NDArray[np.uint32]]:
    """The camera's view of table, arm, grippers and cloth (:func:`edopipe.sim.depthcam.render`,
    its draws from ``noise``); points in the optical frame (NaN: no depth), packed colours."""
    faces = grid_mesh(CLOTH_NODES, CLOTH_NODES, CLOTH, CLOTH).faces
    bodies = [
        box((0.0, -0.6, -0.05), (1.2, 0.6, 0.0), np.eye(4), TABLE),  # the table top, z = 0
        *gripper_bodies(m.ga[i], _ROT_A, JAW_WIDTH),
        *gripper_bodies(m.ga[i] * MIRROR, _ROT_B, JAW_WIDTH),
        Body(cloth, faces, CLOTH_LABEL),
    ]
    if arm:
        length = ARM_X[1] - ARM_X[0]
        bodies.append(cylinder_x(ARM_R, length, (sum(ARM_X) / 2, 0.0, ARM_Z), ARM))
    frame = render(cam.view, bodies, noise)
    pts, label = frame.points.reshape(-1, 3), frame.labels.ravel()
    bad = np.isnan(pts).any(axis=1)
    base = np.where(
        label[:, None] == CLOTH_LABEL, np.array(tex.colour), _PALETTE[np.minimum(label, 4)]
    )
    c = np.clip(base * (1.0 + 0.04 * rng.standard_normal(len(pts)))[:, None], 0, 255)
    c = c.astype(np.uint32)
    return pts, np.where(bad, 0, (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype(np.uint32)


def _quat(rot: F64) -> F64:
    from scipy.spatial.transform import Rotation

    return np.asarray(Rotation.from_matrix(rot).as_quat(), np.float64)  # x, y, z, w


def _tf_msg(ts: Any, t_ns: int, items: Sequence[tuple[str, str, Any, Any]]) -> bytes:
    """A TFMessage of (parent, child, translation, rotation xyzw) items, serialised."""
    T = ts.types
    vec, rot = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    tf, stamped = T["geometry_msgs/msg/Transform"], T["geometry_msgs/msg/TransformStamped"]
    tfs = [
        stamped(_header(ts, t_ns, parent), child, tf(vec(*map(float, p)), rot(*map(float, q))))
        for parent, child, p, q in items
    ]
    return bytes(ts.serialize_cdr(T[_TF](transforms=tfs), _TF))


def _stamps(t0: int, start: float, hz: float, duration: float) -> NDArray[np.int64]:
    k = np.arange(math.floor((duration - start) * hz))
    return t0 + np.round((start + k / hz) * 1e9).astype(np.int64)


def _write_bag(
    path: Path, env: str, tex: Textile, spec: RealSpec, cam: _Camera, t0: int, rng: Any
) -> None:
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    motion = pull_motion if env == "pull" else bandage_motion
    duration = spec.pull_seconds if env == "pull" else spec.levels * spec.level_seconds
    ident = (0.0, 0.0, 0.0, 1.0)
    static = [
        ("base_link", "camera_link", cam.link[:3, 3], _quat(cam.link[:3, :3])),
        ("camera_link", "camera_depth_optical_frame", cam.optical_in_link[:3, 3],
         _quat(cam.optical_in_link[:3, :3])),
        ("left_tool", "ft_a", (0.0, 0.0, -FT_LEVER), ident),
        ("right_tool", "ft_b", (0.0, 0.0, -FT_LEVER), ident),
    ]  # fmt: skip
    events = [(t0, 4, _tf_msg(ts, t0, static))]  # (log time, topic index, CDR bytes)
    events += _tf_events(ts, env, tex, spec, t0, duration, rng)
    events += _wrench_events(ts, env, tex, spec, t0, duration, rng)
    if env == "bandage":
        st = _stamps(t0, 0.0, spec.command_hz, duration)
        f, j = level_of(spec, (st - t0) / 1e9)
        for t, level in zip(st.tolist(), f[j].tolist(), strict=True):
            events.append((t, 5, bytes(ts.serialize_cdr(T[_F64](data=level), _F64))))
    events.sort(key=lambda e: (e[0], e[1]))
    clouds = _stamps(t0, 0.033, spec.cloud_hz, duration)
    logs = clouds + np.round(rng.uniform(0.030, 0.038, len(clouds)) * 1e9).astype(np.int64)
    m = motion(tex, spec, (clouds - t0) / 1e9)
    phase = float(rng.uniform(0, 2 * np.pi))
    noise = stream_rng(spec.sensors, tex.sample_id, env, "camera")
    pf = T["sensor_msgs/msg/PointField"]
    fields = [pf(name=c, offset=o, datatype=7, count=1) for c, o in _FIELDS]
    keep = Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL,
               _QT(0, 0), _QT(0, 0), QosLiveliness.AUTOMATIC, _QT(0, 0), False)  # fmt: skip
    topics = [("/camera/depth/points", _CLOUD), (spec.wrench_topics[0], _WRENCH),
              (spec.wrench_topics[1], _WRENCH), ("/tf", _TF), ("/tf_static", _TF),
              ("/bandage/force_cmd", _F64)][: 6 if env == "bandage" else 5]  # fmt: skip
    writer = Writer(path, version=9, storage_plugin=StoragePlugin[spec.storage.upper()])
    if spec.compress and spec.storage == "mcap":
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer as bag:
        conns = [
            bag.add_connection(name, kind, typestore=ts,
                               offered_qos_profiles=[keep] if name == "/tf_static" else [])
            for name, kind in topics
        ]  # fmt: skip
        pos = 0
        for k, (stamp_ns, log) in enumerate(zip(clouds.tolist(), logs.tolist(), strict=True)):
            end = bisect_right(events, (log, 9), pos)  # what was logged before this cloud
            for t, topic, payload in events[pos:end]:
                bag.write(conns[topic], t, payload)
            pos = end
            cloth = cloth_points(env, tex, m, k, CLOTH_NODES, phase)
            pts, rgb = _render(cam, cloth, m, k, env != "pull", tex, rng, noise)
            buf = np.zeros(len(pts), _POINT)
            buf["x"], buf["y"], buf["z"], buf["rgb"] = pts[:, 0], pts[:, 1], pts[:, 2], rgb
            h, w = cam.view.shape
            msg = T[_CLOUD](
                header=_header(ts, stamp_ns, "camera_depth_optical_frame"), height=h, width=w,
                fields=fields, is_bigendian=False, point_step=32, row_step=32 * w,
                data=buf.view(np.uint8), is_dense=False,
            )  # fmt: skip
            bag.write(conns[0], log, ts.serialize_cdr(msg, _CLOUD))
        for t, topic, payload in events[pos:]:
            bag.write(conns[topic], t, payload)


_Event = tuple[int, int, bytes]  # (log time, topic index, CDR bytes)


def _tf_events(
    ts: Any, env: str, tex: Textile, spec: RealSpec, t0: int, duration: float, rng: Any
) -> list[_Event]:
    """Both grippers' tracked poses on /tf, at the tf rate, with the tracker's noise."""
    motion = pull_motion if env == "pull" else bandage_motion
    st = _stamps(t0, 0.0, spec.tf_hz, duration)
    m = motion(tex, spec, (st - t0) / 1e9)
    ga, gb = (g + rng.normal(0.0, 3e-5, g.shape) for g in (m.ga, m.ga * MIRROR))  # tracking
    qa, qb = _quat(_ROT_A), _quat(_ROT_B)
    events: list[_Event] = []
    for k, t in enumerate(st.tolist()):
        pair = [("base_link", "left_tool", ga[k], qa), ("base_link", "right_tool", gb[k], qb)]
        events.append((t + 200_000, 3, _tf_msg(ts, t, pair)))
    return events


def _wrench_events(
    ts: Any, env: str, tex: Textile, spec: RealSpec, t0: int, duration: float, rng: Any
) -> list[_Event]:
    """Both F/T sensors' wrenches in their own frames, at the sensor rate, read through the
    rig's force noise (edopipe.sim.sensors)."""
    T = ts.types
    motion = pull_motion if env == "pull" else bandage_motion
    vec = T["geometry_msgs/msg/Vector3"]
    events: list[_Event] = []
    for topic, frame, start, rot in ((1, "ft_a", 0.0, _ROT_A), (2, "ft_b", 7e-4, _ROT_B)):
        st = _stamps(t0, start, spec.wrench_hz, duration)
        m = motion(tex, spec, (st - t0) / 1e9)
        pull = m.dir_a * (MIRROR if topic == 2 else 1.0) * m.tension[:, None]
        force = (pull + np.array([0, 0, -4.905 * tex.mass])) @ rot  # sensor frame: tool's axes
        exact = WrenchSeries(frame, frame, st, force, np.cross([0.0, 0.0, FT_LEVER], force))
        ft_rng = stream_rng(spec.sensors, tex.sample_id, env, f"force/{frame}")
        read = add_force_noise(exact, sensor_model(Preset.RIG).force, ft_rng)  # bias and noise
        ft = np.hstack([read.force, read.torque])
        logs = st + np.round(rng.uniform(3e-4, 6e-4, len(st)) * 1e9).astype(np.int64)
        # rosbags serialises a template; the messages differ only in the stamp (bytes 4..12,
        # after the CDR header) and in the six doubles that end the message.
        zero = vec(0.0, 0.0, 0.0)
        tpl = T[_WRENCH](_header(ts, 0, frame), T["geometry_msgs/msg/Wrench"](zero, zero))
        rows = np.tile(np.frombuffer(ts.serialize_cdr(tpl, _WRENCH), np.uint8), (len(st), 1))
        stamp = np.stack([st // 10**9, st % 10**9], axis=1).astype("<u4")
        rows[:, 4:12], rows[:, -48:] = stamp.view(np.uint8), ft.astype("<f8").view(np.uint8)
        events += zip(logs.tolist(), [topic] * len(st), map(bytes, rows), strict=True)
    return events


def _toml(value: Any) -> str:
    if isinstance(value, dict):
        keys = [k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else f'"{k}"' for k in value]
        pairs = zip(keys, value.values(), strict=True)
        return "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in pairs) + " }"
    return repr(float(value)) if isinstance(value, float) else '"' + str(value) + '"'


def _manifest(textiles: Sequence[Textile], spec: RealSpec) -> str:
    sensor = {
        "world_frame": "base_link", "gripper_a_frame": "left_tool",
        "gripper_b_frame": "right_tool", "jaw_width": JAW_WIDTH, "jaw_axis": JAW_AXIS,
        "camera": "depth camera 36 deg from vertical, 640x480 with a region of interest",
        "ft_sensor": "6-axis force/torque sensor at each wrist",
        "wrench_topics": {spec.wrench_topics[0]: "a", spec.wrench_topics[1]: "b"},
    }  # fmt: skip
    actions = {
        "pull": {"from": "tf", "measure": "separation"},
        "bandage": {"topic": "/bandage/force_cmd", "field": "data", "unit": "N"},
    }
    unlabelled = ", ".join(t.sample_id for t in textiles if not t.labelled) or "none"
    lines = [
        spec_header(spec),
        "# a pulling exploratory action (tNN-pull) and a partial bandage (tNN-bandage) each.",
        f"# Without physical properties: {unlabelled}.",
        "",
        "[defaults]",
        f"sensor = {_toml(sensor)}",
    ]
    for t in textiles:
        for env, action in actions.items():
            entry: dict[str, Any] = {"recording": f"{t.sample_id}-{env}", "sample_id": t.sample_id}
            entry["environment"] = env
            entry["textile"] = {"material": t.material, "construction": t.construction}
            if t.labelled:
                entry["physical"] = {"elastic_stiffness": t.elastic_stiffness, "bending": t.bending}
            lines += ["", "[[recording]]", *(f"{k} = {_toml(v)}" for k, v in entry.items())]
            lines.append(f"action = {_toml(action)}")
    return "\n".join(lines) + "\n"


def _write_bags(root: Path, chosen: Sequence[Textile], spec: RealSpec) -> None:
    """A pull and a bandage bag of every textile, into ``root``."""
    cam = _camera(spec.points)
    for i, tex in enumerate(chosen):
        for e, env in enumerate(("pull", "bandage")):
            t0 = BASE_STAMP_NS + (600 * i + 120 * e) * 10**9  # 10 minutes per textile
            rng = np.random.default_rng([spec.seed, i, e])
            _write_bag(root / f"{tex.sample_id}-{env}", env, tex, spec, cam, t0, rng)


def _resolved(spec: RealSpec | None, small: bool, **given: Any) -> RealSpec:
    """``spec`` (default :class:`RealSpec`) with :data:`SMALL` when ``small`` and then every
    given keyword that is not None; UsageError naming every value out of range."""
    changes = {k: v for k, v in given.items() if v is not None}
    spec = replace(spec or RealSpec(), **{**(SMALL if small else {}), **changes})
    ids = [f"t{i + 1:02d}" for i in range(spec.textiles)]
    checks = (
        ("textiles must be 1..99", 1 <= spec.textiles <= 99),
        ("levels must be at least 2", spec.levels >= 2),
        ("cloud_hz must be 1..60", 1 <= spec.cloud_hz <= 60),
        ("points must be 200..50000", 200 <= spec.points <= 50_000),  # the ROI fits 640x480
        ("storage must be mcap or sqlite3", spec.storage in ("mcap", "sqlite3")),
        ("without_properties must name textiles of the set",
         set(spec.without_properties or ()) <= set(ids)),
        ("sensor_seed must be a non-negative integer",
         spec.sensor_seed is None or (type(spec.sensor_seed) is int and spec.sensor_seed >= 0)),
    )  # fmt: skip
    if problems := [what for what, ok in checks if not ok]:
        raise UsageError(f"Cannot write the sample set: {'; '.join(problems)}.")
    return spec


def write_real_samples(
    out_dir: Path | str,
    spec: RealSpec | None = None,
    *,
    textiles: int | None = None,
    seed: int | None = None,
    levels: int | None = None,
    cloud_hz: float | None = None,
    points: int | None = None,
    storage: str | None = None,
    small: bool = False,
    without_properties: Sequence[str] | None = None,
    sensor_seed: int | None = None,
) -> RealSampleSet:
    """Write realistic robot recordings of ``textiles`` textiles (default 4) into ``out_dir``.

    The keywords override ``spec`` (default :class:`RealSpec`); ``small`` applies
    :data:`SMALL` (fewer points, 0.2 s levels, a 3.5 s pull) before them. Byte-deterministic
    for the same arguments: seeded noise, stamps from the fixed ``BASE_STAMP_NS``. Refuses an
    existing non-empty ``out_dir``; the set is written beside it, then renamed into place.

    Layout: ``out_dir/manifest.toml`` (``[defaults]`` sensor: frames, ``jaw_width``,
    ``jaw_axis``; one ``[[recording]]`` per bag: ``sample_id = "tNN"``, environment, textile,
    ``physical`` (elastic_stiffness, bending) unless the textile is in ``without_properties``
    (default: the last one), ``action``), and per textile ``tNN-pull/`` and ``tNN-bandage/``,
    rosbag2 folders (metadata.yaml; MCAP with zstd chunks, or sqlite3) with these topics
    (header stamps are capture times; log times come a realistic latency later):

    - ``/camera/depth/points`` sensor_msgs/PointCloud2 at ``cloud_hz`` (10) in
      ``camera_depth_optical_frame`` (z forward, x right, y down) of a depth camera 36 deg from
      vertical: organised (a region of interest of 640x480), PCL's padded layout (x, y, z
      float32 at 0, 4, 8, packed rgb float32 at 16, point_step 32), ``is_dense`` false with
      6-9 % NaN (dropouts, depth edges, the second imager's shadows); cloth, table, grippers
      and arm, as the rig's depth camera sees them (:mod:`edopipe.sim.sensors`, rendered by
      :mod:`edopipe.sim.depthcam`: 2 mm depth noise at the cloth, 4 mm at the table).
    - ``/ft_a/wrench``, ``/ft_b/wrench`` (``spec.wrench_topics``; the manifest's
      ``sensor.wrench_topics`` names them sensors ``a`` and ``b``)
      geometry_msgs/WrenchStamped at 500 Hz, frames ``ft_a``
      and ``ft_b`` (tool orientation, 5 cm behind the tool point), with the rig's F/T bias and
      noise (:data:`edopipe.sim.sensors.HEX_E`).
    - ``/tf`` at 100 Hz: ``base_link -> left_tool`` (gripper A, +y) and ``-> right_tool`` (B,
      -y); tool x runs along the jaw (base_link x), z towards the other gripper.
    - ``/tf_static`` once, TRANSIENT_LOCAL: ``base_link -> camera_link ->
      camera_depth_optical_frame``, ``left_tool -> ft_a``, ``right_tool -> ft_b``.
    - bandage only: ``/bandage/force_cmd`` std_msgs/Float64 at 20 Hz, each gripper's commanded
      pull [N]: ``levels`` steps from 0 to 1 N, 0.5 s each.

    Camera and force noise are drawn from :func:`edopipe.sim.sensors.stream_rng` of the seed
    (``sensor_seed`` where given), the textile's sample id, the environment and the stream; the
    rest (tracking noise, latencies, colours) from the recording's own generator of the seed.
    So ``sensor_seed`` records the same set again, the same textiles, motions and stamps, through
    independent camera and F/T noise: a second measurement of every δG.

    The physics is analytic (:mod:`edopipe.ingest.textiles`).
    """
    spec = _resolved(
        spec,
        small,
        textiles=textiles,
        seed=seed,
        levels=levels,
        cloud_hz=cloud_hz,
        points=points,
        storage=storage,
        without_properties=None if without_properties is None else tuple(without_properties),
        sensor_seed=sensor_seed,
    )
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise OutputExistsError(f"{out} already exists and is not empty; choose a new folder.")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        chosen = textiles_of(spec)
        _write_bags(tmp, chosen, spec)
        (tmp / "manifest.toml").write_text(_manifest(chosen, spec), encoding="utf-8")
        if out.exists():
            out.rmdir()
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    bags = tuple(out / f"{t.sample_id}-{env}" for t in chosen for env in ("pull", "bandage"))
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    return RealSampleSet(out, out / "manifest.toml", bags, chosen, spec, size)
