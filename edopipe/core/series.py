"""Typed, immutable series of an episode's streams (wrenches, clouds, graphs, line lists,
actions, transforms), with their protobuf encoding and decoding.

Times are integer nanoseconds (``t_ns``). Arrays are numpy at the edges: a series holds one
array per field, with the sample axis first. The episode's metadata and the closed sets it
names are :mod:`edopipe.core.records`."""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edopipe._proto.edopipe import Action_pb2, ClothGraph_pb2, Wrench_pb2
from edopipe._proto.foxglove import (
    FrameTransforms_pb2,
    LinePrimitive_pb2,
    PackedElementField_pb2,
    PointCloud_pb2,
    SceneUpdate_pb2,
)
from edopipe.core.records import ActionKind
from edopipe.errors import CorruptFileError, InputError


def _f64(a: Any, shape_tail: tuple[int, ...], name: str) -> NDArray[np.float64]:
    arr = np.ascontiguousarray(a, dtype=np.float64)
    if arr.shape[1:] != shape_tail:
        raise ValueError(f"{name} must have shape (N, {', '.join(map(str, shape_tail))})")
    return arr


def _times(t_ns: Any) -> NDArray[np.int64]:
    arr = np.ascontiguousarray(t_ns, dtype=np.int64)
    if arr.ndim != 1:
        raise ValueError("t_ns must be one-dimensional")
    return arr


@dataclass(frozen=True, eq=False)
class WrenchSeries:
    """Force [N] and torque [N m] of one sensor over time, each of shape (N, 3)."""

    sensor_id: str
    frame_id: str
    t_ns: NDArray[np.int64]
    force: NDArray[np.float64]
    torque: NDArray[np.float64]

    SCHEMA = "edopipe.Wrench"

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_ns", _times(self.t_ns))
        object.__setattr__(self, "force", _f64(self.force, (3,), "force"))
        object.__setattr__(self, "torque", _f64(self.torque, (3,), "torque"))
        if not len(self.t_ns) == len(self.force) == len(self.torque):
            raise ValueError("t_ns, force and torque must have the same length")

    def __len__(self) -> int:
        return len(self.t_ns)

    def encode(self) -> Iterator[tuple[int, bytes]]:
        """Yield (t_ns, protobuf bytes) per sample."""
        msg = Wrench_pb2.Wrench(frame_id=self.frame_id, sensor_id=self.sensor_id)
        for t, f, q in zip(
            self.t_ns.tolist(), self.force.tolist(), self.torque.tolist(), strict=True
        ):
            _stamp(msg, t)
            msg.force.x, msg.force.y, msg.force.z = f
            msg.torque.x, msg.torque.y, msg.torque.z = q
            yield t, msg.SerializeToString()

    @classmethod
    def decode(cls, payloads: Sequence[bytes]) -> WrenchSeries:
        """Decode the protobuf payloads of one sensor into a series."""
        parse = Wrench_pb2.Wrench.FromString
        times: list[int] = []
        values: list[tuple[float, ...]] = []
        sensor = frame = ""
        for data in payloads:
            m = parse(data)
            ts, f, q = m.timestamp, m.force, m.torque
            times.append(ts.seconds * 1_000_000_000 + ts.nanos)
            values.append((f.x, f.y, f.z, q.x, q.y, q.z))
        if payloads:
            sensor, frame = m.sensor_id, m.frame_id
        t = np.array(times, np.int64)
        fq = np.array(values, np.float64).reshape(-1, 6)
        return cls(sensor, frame, t, fq[:, :3], fq[:, 3:])


_NUMERIC = {
    PackedElementField_pb2.PackedElementField.UINT8: np.dtype("u1"),
    PackedElementField_pb2.PackedElementField.INT8: np.dtype("i1"),
    PackedElementField_pb2.PackedElementField.UINT16: np.dtype("<u2"),
    PackedElementField_pb2.PackedElementField.INT16: np.dtype("<i2"),
    PackedElementField_pb2.PackedElementField.UINT32: np.dtype("<u4"),
    PackedElementField_pb2.PackedElementField.INT32: np.dtype("<i4"),
    PackedElementField_pb2.PackedElementField.FLOAT32: np.dtype("<f4"),
    PackedElementField_pb2.PackedElementField.FLOAT64: np.dtype("<f8"),
}


@dataclass(frozen=True, eq=False)
class PointCloud:
    """One point cloud: float32 points (N, 3) in ``frame_id`` plus optional per-point fields."""

    t_ns: int
    frame_id: str
    points: NDArray[np.float32]
    fields: Mapping[str, NDArray[np.float32]] = field(default_factory=dict)

    SCHEMA = "foxglove.PointCloud"

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError("points must have shape (N, 3)")
        object.__setattr__(self, "points", pts)
        extra = {k: np.asarray(v, dtype=np.float32) for k, v in self.fields.items()}
        for k, v in extra.items():
            if v.shape != (len(pts),):
                raise ValueError(f"field {k!r} must have one value per point")
        object.__setattr__(self, "fields", extra)
        object.__setattr__(self, "_packed", None)

    @classmethod
    def from_packed(
        cls, t_ns: int, frame_id: str, packed: NDArray[np.float32], names: Sequence[str]
    ) -> PointCloud:
        """A cloud over an (N, 3 + k) little-endian float32 array laid out x, y, z, extras.

        The points and fields are views of ``packed`` and :meth:`encode` writes it as is, so a
        cloud that arrives in this layout is never unpacked and repacked.
        """
        if packed.dtype != np.dtype("<f4") or packed.ndim != 2 or not packed.flags.c_contiguous:
            raise ValueError("packed must be a C-contiguous (N, 3 + k) little-endian float32 array")
        if tuple(names[:3]) != ("x", "y", "z") or len(names) != packed.shape[1]:
            raise ValueError("names must be x, y, z followed by one name per extra column")
        cloud = cls(
            t_ns, frame_id, packed[:, :3], {n: packed[:, 3 + i] for i, n in enumerate(names[3:])}
        )
        object.__setattr__(cloud, "_packed", packed)
        return cloud

    def __len__(self) -> int:
        return len(self.points)

    def encode(self) -> bytes:
        """Encode as a foxglove.PointCloud: packed little-endian float32 x, y, z, then extras."""
        names = ["x", "y", "z", *self.fields]
        stride = 4 * len(names)
        packed: NDArray[np.float32]
        if getattr(self, "_packed", None) is not None:
            packed = self._packed  # type: ignore[attr-defined]
        elif self.fields:
            packed = np.empty((len(self.points), len(names)), dtype="<f4")
            packed[:, :3] = self.points
            for i, v in enumerate(self.fields.values()):
                packed[:, 3 + i] = v
        else:
            packed = np.ascontiguousarray(self.points, dtype="<f4")
        msg = PointCloud_pb2.PointCloud(frame_id=self.frame_id, point_stride=stride)
        _stamp(msg, self.t_ns)
        msg.pose.orientation.w = 1.0
        for i, name in enumerate(names):
            msg.fields.add(
                name=name, offset=4 * i, type=PackedElementField_pb2.PackedElementField.FLOAT32
            )
        msg.data = packed.tobytes()
        return msg.SerializeToString()

    @classmethod
    def decode(cls, data: bytes, *, where: str = "point cloud") -> PointCloud:
        """Decode a foxglove.PointCloud with any field layout; the pose is applied to the points."""
        msg = PointCloud_pb2.PointCloud.FromString(data)
        stride = int(msg.point_stride)
        names, formats, offsets = [], [], []
        for f in msg.fields:
            if f.type not in _NUMERIC:
                raise CorruptFileError(f"{where}: field {f.name!r} has unknown numeric type.")
            names.append(f.name)
            formats.append(_NUMERIC[f.type])
            offsets.append(int(f.offset))
        if not {"x", "y", "z"} <= set(names):
            raise CorruptFileError(f"{where}: the cloud lacks one of the x, y, z fields.")
        if stride <= 0 or len(msg.data) % stride:
            raise CorruptFileError(
                f"{where}: {len(msg.data)} data bytes are not a multiple of the point stride "
                f"{stride}."
            )
        try:
            dtype = np.dtype(
                {"names": names, "formats": formats, "offsets": offsets, "itemsize": stride}
            )
        except ValueError as err:
            raise CorruptFileError(f"{where}: the field layout is invalid ({err}).") from err
        rec = np.frombuffer(msg.data, dtype=dtype)
        pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float32)
        p, o = msg.pose.position, msg.pose.orientation
        quat = (o.x, o.y, o.z, o.w)
        if (quat != (0.0, 0.0, 0.0, 1.0) and quat != (0.0, 0.0, 0.0, 0.0)) or (p.x, p.y, p.z) != (
            0.0,
            0.0,
            0.0,
        ):
            rot = quat_to_matrix(np.array(quat if any(quat) else (0, 0, 0, 1), np.float64))
            pts = (pts @ rot.T.astype(np.float32)) + np.array([p.x, p.y, p.z], np.float32)
        extra = {n: rec[n].astype(np.float32) for n in names if n not in ("x", "y", "z")}
        return cls(_unstamp(msg), msg.frame_id, pts, extra)


class NodeOrder(Enum):
    """Order of the nodes in a ClothGraph (see schemas/edopipe/ClothGraph.proto)."""

    ROW_MAJOR_A_TO_B = ClothGraph_pb2.ClothGraph.ROW_MAJOR_A_TO_B
    MESH_VERTEX_ORDER = ClothGraph_pb2.ClothGraph.MESH_VERTEX_ORDER


@dataclass(frozen=True, eq=False)
class GraphSeries:
    """Cloth graphs over time: positions float32 (N, V, 3) with V = rows * cols for grids."""

    t_ns: NDArray[np.int64]
    positions: NDArray[np.float32]
    rows: int
    cols: int
    frame_id: str = "world"
    node_order: NodeOrder = NodeOrder.ROW_MAJOR_A_TO_B
    valid: NDArray[np.bool_] | None = None
    edges: NDArray[np.uint32] | None = None

    SCHEMA = "edopipe.ClothGraph"

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_ns", _times(self.t_ns))
        pos = np.ascontiguousarray(self.positions, dtype=np.float32)
        if pos.ndim != 3 or pos.shape[2] != 3 or pos.shape[0] != len(self.t_ns):
            raise ValueError("positions must have shape (N, V, 3) with N = len(t_ns)")
        if self.edges is None and pos.shape[1] != self.rows * self.cols:
            raise ValueError("a grid graph needs V = rows * cols nodes")
        object.__setattr__(self, "positions", pos)
        if self.valid is not None:
            valid = np.ascontiguousarray(self.valid, dtype=np.bool_)
            if valid.shape != pos.shape[:2]:
                raise ValueError("valid must have shape (N, V)")
            object.__setattr__(self, "valid", valid)
        if self.edges is not None:
            edges = np.ascontiguousarray(self.edges, dtype=np.uint32)
            if edges.ndim != 2 or edges.shape[1] != 2 or (edges >= pos.shape[1]).any():
                raise ValueError("edges must be (E, 2) node indices")
            object.__setattr__(self, "edges", edges)

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def grid(self) -> NDArray[np.float32]:
        """Positions reshaped to (N, rows, cols, 3); only for grid topologies."""
        return self.positions.reshape(len(self), self.rows, self.cols, 3)

    def encode(self) -> Iterator[tuple[int, bytes]]:
        """Yield (t_ns, protobuf bytes) per graph."""
        topo = (
            ClothGraph_pb2.ClothGraph.EXPLICIT
            if self.edges is not None
            else ClothGraph_pb2.ClothGraph.GRID
        )
        msg = ClothGraph_pb2.ClothGraph(
            frame_id=self.frame_id,
            rows=self.rows,
            cols=self.cols,
            node_order=self.node_order.value,
            topology=topo,
            node_count=self.positions.shape[1],
            edges=b"" if self.edges is None else self.edges.astype("<u4").tobytes(),
        )
        for i, t in enumerate(self.t_ns.tolist()):
            _stamp(msg, t)
            msg.positions = self.positions[i].astype("<f4", copy=False).tobytes()
            if self.valid is not None:
                msg.valid = self.valid[i].astype(np.uint8).tobytes()
            yield t, msg.SerializeToString()

    @classmethod
    def decode(cls, payloads: Sequence[bytes], *, where: str = "graph") -> GraphSeries:
        """Decode the protobuf payloads of one graph topic into a series."""
        msgs = [ClothGraph_pb2.ClothGraph.FromString(d) for d in payloads]
        if not msgs:
            raise InputError(f"{where}: there are no graphs to decode.")
        first = msgs[0]
        v = int(first.node_count)
        pos = np.empty((len(msgs), v, 3), np.float32)
        valid = None
        for i, m in enumerate(msgs):
            if len(m.positions) != 12 * v or m.node_count != v:
                raise CorruptFileError(
                    f"{where}: graph {i} holds {len(m.positions)} position bytes, "
                    f"not 12 x {v} nodes."
                )
            pos[i] = np.frombuffer(m.positions, dtype="<f4").reshape(v, 3)
            if m.valid:
                if len(m.valid) != v:
                    raise CorruptFileError(f"{where}: graph {i} has a malformed validity mask.")
                if valid is None:
                    valid = np.ones((len(msgs), v), np.bool_)
                valid[i] = np.frombuffer(m.valid, dtype=np.uint8).astype(np.bool_)
        edges = None
        if first.topology == ClothGraph_pb2.ClothGraph.EXPLICIT:
            edges = np.frombuffer(first.edges, dtype="<u4").reshape(-1, 2).astype(np.uint32)
        try:
            return cls(
                t_ns=np.array([_unstamp(m) for m in msgs], np.int64),
                positions=pos,
                rows=int(first.rows),
                cols=int(first.cols),
                frame_id=first.frame_id,
                node_order=NodeOrder(first.node_order),
                valid=valid,
                edges=edges,
            )
        except ValueError as err:
            raise CorruptFileError(f"{where}: the graphs are malformed ({err}).") from err


@dataclass(frozen=True, eq=False)
class LineListSeries:
    """Segments between nodes over time, as ``foxglove.SceneUpdate`` messages for a 3D panel.

    Each message holds one entity ``entity_id`` in ``frame_id`` (it replaces the previous one),
    with one ``LINE_LIST`` line primitive: the node positions (N, V, 3) of that time as its points
    and ``edges`` (E, 2) as index pairs into them. ``thickness`` is in pixels (scale-invariant).
    """

    t_ns: NDArray[np.int64]
    positions: NDArray[np.float32]
    edges: NDArray[np.uint32]
    frame_id: str = "world"
    entity_id: str = "cloth"
    thickness: float = 2.0
    color: tuple[float, float, float, float] = (0.2, 0.6, 1.0, 1.0)  # r, g, b, a in [0, 1]

    SCHEMA = "foxglove.SceneUpdate"

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_ns", _times(self.t_ns))
        pos = np.ascontiguousarray(self.positions, dtype=np.float32)
        if pos.ndim != 3 or pos.shape[2] != 3 or pos.shape[0] != len(self.t_ns):
            raise ValueError("positions must have shape (N, V, 3) with N = len(t_ns)")
        edges = np.ascontiguousarray(self.edges, dtype=np.uint32)
        if edges.ndim != 2 or edges.shape[1] != 2 or (edges >= pos.shape[1]).any():
            raise ValueError("edges must be (E, 2) node indices")
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "edges", edges)

    def __len__(self) -> int:
        return len(self.t_ns)

    def encode(self) -> Iterator[tuple[int, bytes]]:
        """Yield (t_ns, protobuf bytes) per time, serialised deterministically."""
        r, g, b, a = self.color
        for i, t in enumerate(self.t_ns.tolist()):
            msg = SceneUpdate_pb2.SceneUpdate()
            entity = msg.entities.add(frame_id=self.frame_id, id=self.entity_id)
            _stamp(entity, t)
            line = entity.lines.add(
                type=LinePrimitive_pb2.LinePrimitive.LINE_LIST,
                thickness=self.thickness,
                scale_invariant=True,
                indices=self.edges.reshape(-1).tolist(),
            )
            line.pose.orientation.w = 1.0
            line.color.r, line.color.g, line.color.b, line.color.a = r, g, b, a
            for x, y, z in self.positions[i].astype(np.float64).tolist():
                line.points.add(x=x, y=y, z=z)
            yield t, msg.SerializeToString(deterministic=True)


@dataclass(frozen=True, eq=False)
class ActionSeries:
    """The discretised actions of an episode: values (N,) in SI units and their level indices."""

    kind: ActionKind
    t_ns: NDArray[np.int64]
    value: NDArray[np.float64]
    index: NDArray[np.int64]
    levels: int
    max_value: float

    SCHEMA = "edopipe.Action"

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", ActionKind(self.kind))
        object.__setattr__(self, "t_ns", _times(self.t_ns))
        object.__setattr__(self, "value", np.ascontiguousarray(self.value, np.float64))
        object.__setattr__(self, "index", np.ascontiguousarray(self.index, np.int64))
        if not len(self.t_ns) == len(self.value) == len(self.index):
            raise ValueError("t_ns, value and index must have the same length")

    @property
    def unit(self) -> str:
        """SI unit of the values."""
        return _ACTION_UNITS[self.kind]

    def __len__(self) -> int:
        return len(self.t_ns)

    def encode(self) -> Iterator[tuple[int, bytes]]:
        """Yield (t_ns, protobuf bytes) per action."""
        kind = (
            Action_pb2.Action.DISPLACEMENT
            if self.kind is ActionKind.DISPLACEMENT
            else Action_pb2.Action.FORCE
        )
        msg = Action_pb2.Action(
            kind=kind, unit=self.unit, levels=self.levels, max_value=self.max_value
        )
        for t, v, i in zip(
            self.t_ns.tolist(), self.value.tolist(), self.index.tolist(), strict=True
        ):
            _stamp(msg, t)
            msg.value, msg.index = v, i
            yield t, msg.SerializeToString()

    @classmethod
    def decode(cls, payloads: Sequence[bytes], *, where: str = "actions") -> ActionSeries:
        """Decode the protobuf payloads of the action topic."""
        msgs = [Action_pb2.Action.FromString(d) for d in payloads]
        if not msgs:
            raise InputError(f"{where}: there are no actions to decode.")
        kinds = {m.kind for m in msgs}
        if len(kinds) != 1 or kinds - {Action_pb2.Action.DISPLACEMENT, Action_pb2.Action.FORCE}:
            raise CorruptFileError(f"{where}: actions must all be of one known kind.")
        kind = (
            ActionKind.DISPLACEMENT
            if msgs[0].kind == Action_pb2.Action.DISPLACEMENT
            else ActionKind.FORCE
        )
        return cls(
            kind=kind,
            t_ns=np.array([_unstamp(m) for m in msgs], np.int64),
            value=np.array([m.value for m in msgs], np.float64),
            index=np.array([m.index for m in msgs], np.int64),
            levels=int(msgs[0].levels),
            max_value=float(msgs[0].max_value),
        )


@dataclass(frozen=True, eq=False)
class TransformSeries:
    """The pose of ``child`` in ``parent`` over time: translation (N, 3), rotation xyzw (N, 4)."""

    parent: str
    child: str
    t_ns: NDArray[np.int64]
    translation: NDArray[np.float64]
    rotation: NDArray[np.float64]

    SCHEMA = "foxglove.FrameTransforms"

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_ns", _times(self.t_ns))
        object.__setattr__(self, "translation", _f64(self.translation, (3,), "translation"))
        object.__setattr__(self, "rotation", _f64(self.rotation, (4,), "rotation"))
        if not len(self.t_ns) == len(self.translation) == len(self.rotation):
            raise ValueError("t_ns, translation and rotation must have the same length")

    def __len__(self) -> int:
        return len(self.t_ns)

    def at(self, t_ns: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Return (translation, rotation) of the latest sample stamped at or before ``t_ns``."""
        i = int(np.searchsorted(self.t_ns, t_ns, side="right")) - 1
        if i < 0:
            raise InputError(
                f"No transform {self.parent} -> {self.child} is stamped at or before "
                f"t = {t_ns} ns; the first is at {int(self.t_ns[0]) if len(self) else 'none'}."
            )
        return self.translation[i], self.rotation[i]

    def matrix_at(self, t_ns: int) -> NDArray[np.float64]:
        """Return the 4x4 homogeneous transform child -> parent at ``t_ns``."""
        trans, rot = self.at(t_ns)
        out = np.eye(4)
        out[:3, :3] = quat_to_matrix(rot)
        out[:3, 3] = trans
        return out


def encode_transforms(series: Sequence[TransformSeries]) -> Iterator[tuple[int, bytes]]:
    """One foxglove.FrameTransforms message per distinct timestamp, in time order."""
    rows: list[tuple[int, int, int]] = []
    for s_i, s in enumerate(series):
        rows.extend((t, s_i, j) for j, t in enumerate(s.t_ns.tolist()))
    rows.sort()
    i = 0
    while i < len(rows):
        t = rows[i][0]
        msg = FrameTransforms_pb2.FrameTransforms()
        while i < len(rows) and rows[i][0] == t:
            _, s_i, j = rows[i]
            s = series[s_i]
            tf = msg.transforms.add(parent_frame_id=s.parent, child_frame_id=s.child)
            _stamp(tf, t)
            tf.translation.x, tf.translation.y, tf.translation.z = s.translation[j].tolist()
            tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = s.rotation[j].tolist()
            i += 1
        yield t, msg.SerializeToString()


def decode_transforms(payloads: Sequence[bytes]) -> list[TransformSeries]:
    """Decode FrameTransforms payloads into one series per (parent, child) pair."""
    acc: dict[tuple[str, str], list[tuple[int, tuple[float, ...]]]] = {}
    for data in payloads:
        for tf in FrameTransforms_pb2.FrameTransforms.FromString(data).transforms:
            r, q = tf.translation, tf.rotation
            acc.setdefault((tf.parent_frame_id, tf.child_frame_id), []).append(
                (_unstamp(tf), (r.x, r.y, r.z, q.x, q.y, q.z, q.w))
            )
    out = []
    for (parent, child), samples in sorted(acc.items()):
        samples.sort(key=lambda s: s[0])
        arr = np.array([s[1] for s in samples], np.float64).reshape(-1, 7)
        t = np.array([s[0] for s in samples], np.int64)
        out.append(TransformSeries(parent, child, t, arr[:, :3], arr[:, 3:]))
    return out


def quat_to_matrix(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation matrix of a unit quaternion given as x, y, z, w."""
    x, y, z, w = (np.asarray(q, np.float64) / (np.linalg.norm(q) or 1.0)).tolist()
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


_ACTION_UNITS = {ActionKind.DISPLACEMENT: "m", ActionKind.FORCE: "N"}


def _stamp(msg: Any, t_ns: int) -> None:
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(t_ns), 1_000_000_000)


def _unstamp(msg: Any) -> int:
    return int(msg.timestamp.seconds) * 1_000_000_000 + int(msg.timestamp.nanos)
