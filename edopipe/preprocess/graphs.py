"""Cloth graphs: rows x cols node grids picked from simulation meshes or extracted from clouds.

Node order (``NodeOrder.ROW_MAJOR_A_TO_B``): node ``r * cols + c`` is row ``r``, column ``c``.
Row 0 lies on gripper A's edge of the cloth and row ``rows - 1`` on gripper B's edge; the rows
in between follow the cloth from A to B. Columns run along the jaw: column 0 at the ``-axis``
end of the jaw, column ``cols - 1`` at the ``+axis`` end, where ``axis`` is gripper A's jaw axis
(gripper B's axis is flipped, if need be, to point the same way).

From a mesh (:func:`edopipe.preprocess.mesh.grid_from_mesh`) the nodes are mesh vertices.
From a point cloud
(:func:`graph_from_cloud`) they follow Section V-A of the EDO-Net paper: ``cols`` equidistant
nodes along each gripper's jaw, a thin slab of the cloud around the plane through each pair of
corresponding jaw nodes, a 5th-degree polynomial fitted to the slab, and that curve cut into
``rows - 1`` pieces of equal arc length.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from edopipe.core.series import TransformSeries, quat_to_matrix
from edopipe.preprocess.slabs import (
    MIN_GRIPPER_DISTANCE_M,
    GraphExtractionError,
    check_grid_size,
    fit_slabs,
    unit,
)

_WEYL = (math.sqrt(5.0) - 1.0) / 2.0


# --------------------------------------------------------------------------------------------
# Point clouds


@dataclass(frozen=True, eq=False)
class GripperPose:
    """A gripper in the world frame: jaw centre position (3,), optional rotation (x, y, z, w)."""

    position: NDArray[np.float64]
    rotation: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", np.asarray(self.position, np.float64).reshape(3))
        if self.rotation is not None:
            object.__setattr__(self, "rotation", np.asarray(self.rotation, np.float64).reshape(4))

    @classmethod
    def at(cls, series: TransformSeries, t_ns: int) -> GripperPose:
        """The gripper pose of a world -> gripper transform series at ``t_ns``."""
        trans, rot = series.at(t_ns)
        return cls(trans, rot)


@dataclass(frozen=True)
class Preprocess:
    """Cloud preprocessing before the slab fits.

    Points outside the workspace box (and NaN points) are dropped. A cropped cloud of more than
    ``max_points`` points is first thinned to ``max_points`` by a deterministic, well spread
    index subset (golden-ratio sequence: keeps the outlier fraction and the time budget, and
    does not alias with the pixel rows of an organised cloud); it then goes through open3d's
    statistical outlier removal and, when it was large, an open3d voxel downsampling of
    ``voxel`` metres that evens out the density. ``voxel=0`` turns the voxel step off.
    """

    max_points: int = 6000
    nb_neighbors: int = 16
    std_ratio: float = 2.0
    voxel: float = 0.002


@dataclass(frozen=True)
class ExtractionStats:
    """What the extraction of one graph saw: point counts per stage and per slab, the jaws used.

    ``slab_points`` counts each slab's points kept by the fit and ``slab_rms_m`` their RMS
    offset from the curve (NaN for a slab with too few points); ``jaw_width_m`` and
    ``jaw_axes`` (world frame) are those of grippers A and B, given or estimated.
    """

    points_in: int
    points_cropped: int
    points_used: int
    downsampled: bool
    slab_points: tuple[int, ...]
    slab_rms_m: tuple[float, ...]
    jaw_width_m: tuple[float, float]
    jaw_axes: tuple[tuple[float, ...], tuple[float, ...]]


@dataclass(frozen=True, eq=False)
class ExtractedGraph:
    """One graph from a cloud: positions (rows * cols, 3) float32, per-node validity, stats."""

    positions: NDArray[np.float32]
    valid: NDArray[np.bool_]
    estimated_jaw: bool
    stats: ExtractionStats


def transform_points(points: ArrayLike, matrix: ArrayLike) -> NDArray[np.float32]:
    """Apply a 4x4 homogeneous transform to (P, 3) points; returns float32 (P, 3)."""
    pts = np.asarray(points, np.float64)
    m = np.asarray(matrix, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (P, 3), not {pts.shape}")
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise ValueError("matrix must be a finite 4x4 homogeneous transform")
    return (pts @ m[:3, :3].T + m[:3, 3]).astype(np.float32)


def graph_from_cloud(
    points: ArrayLike,
    gripper_a: GripperPose | None,
    gripper_b: GripperPose | None,
    *,
    rows: int = 8,
    cols: int = 8,
    jaw_width: float | None = None,
    jaw_axis: ArrayLike | None = None,
    jaw_axis_local: ArrayLike | None = None,
    slab: float | None = None,
    min_points: int = 20,
    workspace: ArrayLike | None = None,
    degree: int = 5,
    max_gap: float = 0.35,
    preprocess: Preprocess = Preprocess(),
    where: str,
) -> ExtractedGraph:
    """Extract a rows x cols cloth graph from a world-frame point cloud held by two grippers.

    ``jaw_width`` [m] and ``jaw_axis`` (world frame) place ``cols`` equidistant nodes on each jaw,
    centred on the gripper position. Without ``jaw_axis``, ``jaw_axis_local`` (gripper frame)
    and the gripper rotations give each gripper's axis; without either, and without
    ``jaw_width``, the missing part is estimated from the cloth points next to each gripper
    (axis: principal direction; extent: the 5 % and 95 % quantiles, scaled to the full width of
    a uniform strip) and ``estimated_jaw`` is set. ``slab`` is the thickness [m] of the slab
    around the plane through each jaw-node pair (default: half the column spacing); a slab with
    fewer than ``min_points`` points after trimming leaves its interior nodes invalid, placed
    where its neighbouring slabs place theirs relative to their jaw-node lines (interpolated
    between the nearest fitted slab on each side, or copied from the nearest); and so does a
    gap in the slab's points wider than ``max_gap`` (a fraction of the pair distance) for the
    nodes inside it, which are placed on the straight line between the valid nodes on either
    side of the gap. The curve in each
    slab is the in-plane offset from the line between the pair as a polynomial of ``degree`` in
    the position along that line, anchored to pass through both jaw nodes and refitted without
    points beyond 3 robust standard deviations. ``workspace`` is a (2, 3) box [[min], [max]]
    in the world frame (default: the grippers' bounding box grown by 0.75 of the larger of
    their distance and the jaw width). ``where`` names the sample and time in error messages.
    """
    check_grid_size(rows, cols, where)
    pts_in = _check_cloud(points, degree, where)
    ga, gb = _check_grippers(gripper_a, gripper_b, where)
    span = float(np.linalg.norm(gb - ga))
    lo, hi = _workspace(workspace, ga, gb, span, jaw_width, where)
    pts, n_cropped, downsampled = _preprocess(pts_in, lo, hi, preprocess, where)
    _check_enough_points(len(pts), n_cropped, min_points, cols, where)

    axis_a, axis_b, estimated = _jaw_axes(
        pts, ga, gb, gripper_a, gripper_b, jaw_axis, jaw_axis_local, min_points, where
    )
    (nodes_a, wa), (nodes_b, wb), measured = _jaw_nodes(
        pts, ga, gb, axis_a, axis_b, jaw_width, cols, min_points, where
    )
    estimated = estimated or measured
    thickness = _thickness(slab, min(wa, wb), cols, where)
    grid, valid, counts, rms = fit_slabs(
        pts, nodes_a, nodes_b, axis_a, axis_b, rows, thickness, degree, min_points, max_gap, where
    )
    _check_enough_slabs(counts, min_points, cols, where)
    stats = ExtractionStats(
        points_in=len(pts_in),
        points_cropped=n_cropped,
        points_used=len(pts),
        downsampled=downsampled,
        slab_points=tuple(counts),
        slab_rms_m=tuple(rms),
        jaw_width_m=(float(wa), float(wb)),
        jaw_axes=(tuple(axis_a.tolist()), tuple(axis_b.tolist())),
    )
    return ExtractedGraph(
        positions=grid.reshape(rows * cols, 3).astype(np.float32),
        valid=valid.reshape(rows * cols),
        estimated_jaw=estimated,
        stats=stats,
    )


def _check_cloud(points: ArrayLike, degree: int, where: str) -> NDArray[np.float32]:
    """The cloud as (P, 3) float32; GraphExtractionError for a bad shape, an empty cloud or a
    curve degree that cannot bend through both grippers."""
    if degree < 2:
        raise GraphExtractionError(
            f"{where}: the curve degree must be at least 2 to pass through both grippers and "
            f"bend, not {degree}."
        )
    pts = np.asarray(points, np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise GraphExtractionError(
            f"{where}: the point cloud must have shape (P, 3), not {pts.shape}."
        )
    if len(pts) == 0:
        raise GraphExtractionError(
            f"{where}: the point cloud is empty, so no graph can be extracted; check that the "
            "camera recorded the cloth at this time."
        )
    return pts


def _thickness(slab: float | None, width: float, cols: int, where: str) -> float:
    """The slab thickness [m]: ``slab``, or half the column spacing of the narrower jaw."""
    thickness = 0.5 * width / (cols - 1) if slab is None else float(slab)
    if not (math.isfinite(thickness) and thickness > 0):
        raise GraphExtractionError(
            f"{where}: the slab thickness must be a positive number of metres, not {slab}."
        )
    return thickness


def _check_enough_points(n: int, n_cropped: int, min_points: int, cols: int, where: str) -> None:
    """GraphExtractionError when the cleaned cloud cannot fill half of the slabs."""
    n_needed = min_points * math.ceil(cols / 2)
    if n < n_needed:
        raise GraphExtractionError(
            f"{where}: the cloud is far too sparse for a graph: {n} points are left "
            f"after cropping to the workspace and removing outliers ({n_cropped} inside the "
            f"box), fewer than the {n_needed} that half of the {cols} slabs need; check the "
            "workspace box and the camera transform."
        )


def _check_enough_slabs(counts: Sequence[int], min_points: int, cols: int, where: str) -> None:
    """GraphExtractionError when fewer than half of the slabs hold ``min_points`` points."""
    n_valid = sum(c >= min_points for c in counts)
    if n_valid < math.ceil(cols / 2):
        listing = ", ".join(f"slab {j}: {c}" for j, c in enumerate(counts))
        raise GraphExtractionError(
            f"{where}: the cloud is far too sparse for a graph: only {n_valid} of {cols} slabs "
            f"hold at least {min_points} points ({listing}); check the workspace box, the "
            "camera transform and the gripper poses, or lower min_points."
        )


# --------------------------------------------------------------------------------------------
# Helpers


def _jaw_nodes(
    pts: NDArray[np.float64],
    ga: NDArray[np.float64],
    gb: NDArray[np.float64],
    axis_a: NDArray[np.float64],
    axis_b: NDArray[np.float64],
    jaw_width: float | None,
    cols: int,
    min_points: int,
    where: str,
) -> tuple[tuple[NDArray[np.float64], float], tuple[NDArray[np.float64], float], bool]:
    """The ``cols`` equidistant nodes on each jaw and each jaw's width, and whether the widths
    were estimated from the cloth points next to the grippers (no ``jaw_width``)."""
    if jaw_width is None:
        ca, wa = _jaw_extent(pts, ga, gb, axis_a, min_points, "A", where)
        cb, wb = _jaw_extent(pts, gb, ga, axis_b, min_points, "B", where)
    else:
        if not (math.isfinite(jaw_width) and jaw_width > 0):
            raise GraphExtractionError(
                f"{where}: the jaw width must be a positive number of metres, not {jaw_width}."
            )
        ca, cb, wa, wb = ga, gb, float(jaw_width), float(jaw_width)
    frac = np.linspace(-0.5, 0.5, cols)
    nodes_a = ca + frac[:, None] * wa * axis_a
    nodes_b = cb + frac[:, None] * wb * axis_b
    return (nodes_a, wa), (nodes_b, wb), jaw_width is None


def _check_grippers(
    a: GripperPose | None, b: GripperPose | None, where: str
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    for name, g in (("A", a), ("B", b)):
        if g is None:
            raise GraphExtractionError(
                f"{where}: gripper {name} was not found, so the cloth's edges are unknown; "
                "check that the episode's transforms include both grippers at this time."
            )
        if not np.isfinite(g.position).all():
            raise GraphExtractionError(
                f"{where}: the position of gripper {name} is not finite ({g.position.tolist()}); "
                "check the episode's gripper transforms."
            )
    assert a is not None and b is not None
    dist = float(np.linalg.norm(b.position - a.position))
    if dist < MIN_GRIPPER_DISTANCE_M:
        raise GraphExtractionError(
            f"{where}: grippers A and B coincide ({dist * 1e3:.3g} mm apart), so the slabs "
            "between them are undefined; check the gripper frames of the episode."
        )
    return a.position, b.position


def _workspace(
    workspace: ArrayLike | None,
    ga: NDArray[np.float64],
    gb: NDArray[np.float64],
    span: float,
    jaw_width: float | None,
    where: str,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    if workspace is None:
        margin = 0.75 * max(span, jaw_width or 0.0)
        return np.minimum(ga, gb) - margin, np.maximum(ga, gb) + margin
    box = np.asarray(workspace, np.float64)
    if box.shape != (2, 3) or not np.isfinite(box).all() or (box[1] <= box[0]).any():
        raise GraphExtractionError(
            f"{where}: the workspace must be a box [[xmin, ymin, zmin], [xmax, ymax, zmax]] "
            f"with min < max, not {box.tolist()}."
        )
    return box[0], box[1]


def _preprocess(
    pts: NDArray[np.float32],
    lo: NDArray[np.float64],
    hi: NDArray[np.float64],
    pre: Preprocess,
    where: str,
) -> tuple[NDArray[np.float64], int, bool]:
    """Crop, thin, remove outliers and voxel-downsample; returns float64 points."""
    import open3d as o3d

    mid, half = (0.5 * (lo + hi)).astype(np.float32), (0.5 * (hi - lo)).astype(np.float32)
    inside = np.abs(pts[:, 0] - mid[0]) <= half[0]
    inside &= np.abs(pts[:, 1] - mid[1]) <= half[1]
    inside &= np.abs(pts[:, 2] - mid[2]) <= half[2]
    idx = np.flatnonzero(inside)
    n_cropped = len(idx)
    if n_cropped == 0:
        raise GraphExtractionError(
            f"{where}: none of the {len(pts)} cloud points lies inside the workspace box "
            f"{np.round(lo, 3).tolist()} .. {np.round(hi, 3).tolist()} m; check the "
            "camera-to-world transform or widen the workspace."
        )
    large = n_cropped > pre.max_points
    if large:
        idx = idx[_spread_subset(n_cropped, pre.max_points)]
    sel = pts[idx].astype(np.float64)
    try:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sel))
        if len(sel) > pre.nb_neighbors:
            cloud, _ = cloud.remove_statistical_outlier(pre.nb_neighbors, pre.std_ratio)
        if large and pre.voxel > 0:
            cloud = cloud.voxel_down_sample(pre.voxel)
        out = np.asarray(cloud.points)
    except RuntimeError as err:
        raise GraphExtractionError(
            f"{where}: open3d failed to preprocess the cloud ({err}); check the preprocessing "
            "parameters."
        ) from err
    return out, n_cropped, large


def _spread_subset(n: int, m: int) -> NDArray[np.int64]:
    """``m`` distinct indices below ``n``, spread evenly by a golden-ratio step coprime to n."""
    step = round(n * _WEYL)
    while math.gcd(step, n) != 1:
        step += 1
    return np.sort(np.arange(m, dtype=np.int64) * step % n)


def _canonical_sign(v: NDArray[np.float64]) -> NDArray[np.float64]:
    return v if v[int(np.argmax(np.abs(v)))] >= 0 else -v


def _near_gripper(
    pts: NDArray[np.float64], g: NDArray[np.float64], other: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Points in the band next to gripper ``g`` (towards ``other``), projected across the span."""
    u = unit(other - g)
    span = float(np.linalg.norm(other - g))
    band = min(max(0.15 * span, 0.005), 0.03)
    rel = pts - g
    s = rel @ u
    near = rel[(s > 0) & (s <= band)]
    return near - (near @ u)[:, None] * u, u


def _checked_axis(axis: ArrayLike, what: str, where: str) -> NDArray[np.float64]:
    ax = np.asarray(axis, np.float64).reshape(3)
    if not np.isfinite(ax).all() or np.linalg.norm(ax) == 0:
        raise GraphExtractionError(
            f"{where}: the {what} must be a finite non-zero vector, not {ax.tolist()}."
        )
    return unit(ax)


def _jaw_axes(
    pts: NDArray[np.float64],
    ga: NDArray[np.float64],
    gb: NDArray[np.float64],
    pose_a: GripperPose | None,
    pose_b: GripperPose | None,
    jaw_axis: ArrayLike | None,
    jaw_axis_local: ArrayLike | None,
    min_points: int,
    where: str,
) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
    estimated = False
    if jaw_axis is not None:
        axis_a = axis_b = _checked_axis(jaw_axis, "jaw axis", where)
    elif (
        jaw_axis_local is not None
        and pose_a is not None
        and pose_b is not None
        and pose_a.rotation is not None
        and pose_b.rotation is not None
    ):
        local = _checked_axis(jaw_axis_local, "jaw axis in the gripper frame", where)
        axis_a = quat_to_matrix(pose_a.rotation) @ local
        axis_b = quat_to_matrix(pose_b.rotation) @ local
    else:
        axes = []
        for name, g, o in (("A", ga, gb), ("B", gb, ga)):
            near, _ = _near_gripper(pts, g, o)
            if len(near) < min_points:
                raise GraphExtractionError(
                    f"{where}: the jaw axis of gripper {name} cannot be estimated: only "
                    f"{len(near)} cloud points lie next to it; give the jaw axis (ingest "
                    "manifest or flag) or check the gripper pose."
                )
            cov = np.cov(near.T)
            axes.append(_canonical_sign(np.linalg.eigh(cov)[1][:, -1]))
        axis_a, axis_b = axes
        estimated = True
    if float(axis_a @ axis_b) < 0:
        axis_b = -axis_b
    dhat = unit(gb - ga)
    for name, ax in (("A", axis_a), ("B", axis_b)):
        if abs(float(ax @ dhat)) > 0.95:
            raise GraphExtractionError(
                f"{where}: the jaw axis of gripper {name} is nearly parallel to the line between "
                "the grippers, so the slab planes are undefined; check the jaw axis."
            )
    return axis_a, axis_b, estimated


def _jaw_extent(
    pts: NDArray[np.float64],
    g: NDArray[np.float64],
    other: NDArray[np.float64],
    axis: NDArray[np.float64],
    min_points: int,
    name: str,
    where: str,
) -> tuple[NDArray[np.float64], float]:
    near, _ = _near_gripper(pts, g, other)
    if len(near) < min_points:
        raise GraphExtractionError(
            f"{where}: the jaw width at gripper {name} cannot be estimated: only {len(near)} "
            "cloud points lie next to it; give the jaw width (ingest manifest or flag) or check "
            "the gripper pose."
        )
    q05, q95 = np.quantile(near @ axis, [0.05, 0.95])
    width = float(q95 - q05) / 0.9
    if width <= 0:
        raise GraphExtractionError(
            f"{where}: the cloth at gripper {name} has no extent along the jaw; give the jaw "
            "width (ingest manifest or flag)."
        )
    return g + 0.5 * float(q05 + q95) * axis, width
