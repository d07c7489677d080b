"""Cloth graphs extracted from noisy clouds of known surfaces."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray
from scipy.optimize import brentq

from edopipe.core.series import TransformSeries, quat_to_matrix
from edopipe.errors import InputError
from edopipe.preprocess.graphs import (
    ExtractedGraph,
    GraphExtractionError,
    GripperPose,
    Preprocess,
    graph_from_cloud,
    transform_points,
)

CLOTH = 0.2  # m, both along A -> B and along the jaw
NOISE = 0.002  # m, standard deviation per axis
OUTLIERS = 0.05  # fraction of the cloud
MEAN_LIMIT, MAX_LIMIT = 0.003, 0.008  # m
WHERE = "sample 's001' at t = 1000 ns"

F64 = NDArray[np.float64]
RecordProperty = Callable[[str, object], None]


# --------------------------------------------------------------------------------------------
# Known cloth surfaces. Each is a profile x(u), z(u) parametrised by arc length u in [0, CLOTH]
# from gripper A to gripper B, swept along the jaw (y), so a material line u = const is a
# straight jaw-parallel line and equal arc length means equal material spacing.


def _profile(shape: str, u: F64) -> tuple[F64, F64]:
    if shape == "flat":
        return u - CLOTH / 2, np.zeros_like(u)
    if shape == "sagging":  # a catenary with the grippers 0.15 m apart
        span = 0.15
        a = brentq(lambda a: 2 * a * math.sinh(span / (2 * a)) - CLOTH, 0.005, 10.0)
        x = a * np.arcsinh(u / a - math.sinh(span / (2 * a)))
        return x, a * (np.cosh(x / a) - math.cosh(span / (2 * a)))
    if shape == "draped":  # straight, over a cylinder of radius 4 cm, straight again
        r, th = 0.04, math.radians(40.0)
        arc = 2 * th * r
        side = (CLOTH - arc) / 2
        x0 = -(r * math.sin(th) + side * math.cos(th))
        z0 = r * math.cos(th) - side * math.sin(th)
        x, z = np.empty_like(u), np.empty_like(u)
        m1, m3 = u <= side, u > side + arc
        m2 = ~m1 & ~m3
        x[m1], z[m1] = x0 + u[m1] * math.cos(th), z0 + u[m1] * math.sin(th)
        phi = -th + (u[m2] - side) / r
        x[m2], z[m2] = r * np.sin(phi), r * np.cos(phi)
        rest = u[m3] - side - arc
        x[m3] = r * math.sin(th) + rest * math.cos(th)
        z[m3] = r * math.cos(th) - rest * math.sin(th)
        return x, z - z0
    raise AssertionError(shape)


@dataclass(frozen=True)
class Scene:
    cloud: NDArray[np.float32]
    a: F64
    b: F64
    axis: F64
    truth: F64
    workspace: F64


def _rotation(q: tuple[float, float, float, float]) -> F64:
    return quat_to_matrix(np.array(q, np.float64))


def make_scene(
    shape: str,
    *,
    points: int = 30_000,
    seed: int = 0,
    rotation: F64 | None = None,
    offset: tuple[float, float, float] = (0.4, -0.1, 0.3),
    rows: int = 8,
    cols: int = 8,
    hole: tuple[float, float, float] | None = (0.12, 0.03, 0.02),
    noise: float = NOISE,
    outliers: float = OUTLIERS,
) -> Scene:
    """A cloud of a known surface with noise, outliers and a hole (u, v, radius), and its truth."""
    rng = np.random.default_rng(seed)
    rot = np.eye(3) if rotation is None else rotation
    off = np.array(offset)

    def surface(u: F64, v: F64) -> F64:
        x, z = _profile(shape, u)
        return np.stack([x, v, z], axis=-1) @ rot.T + off

    u = rng.uniform(0, CLOTH, points)
    v = rng.uniform(-CLOTH / 2, CLOTH / 2, points)
    if hole is not None:
        keep = (u - hole[0]) ** 2 + (v - hole[1]) ** 2 > hole[2] ** 2
        u, v = u[keep], v[keep]
    cloth = surface(u, v) + rng.normal(0, noise, (len(u), 3))
    lo, hi = cloth.min(axis=0) - 0.03, cloth.max(axis=0) + 0.03
    n_out = round(outliers * len(cloth) / (1 - outliers))
    cloud = np.concatenate([cloth, rng.uniform(lo, hi, (n_out, 3))])
    rng.shuffle(cloud)
    gu, gv = np.meshgrid(
        np.linspace(0, CLOTH, rows), np.linspace(-CLOTH / 2, CLOTH / 2, cols), indexing="ij"
    )
    return Scene(
        cloud=cloud.astype(np.float32),
        a=surface(np.zeros(1), np.zeros(1))[0],
        b=surface(np.full(1, CLOTH), np.zeros(1))[0],
        axis=rot @ np.array([0.0, 1.0, 0.0]),
        truth=surface(gu.ravel(), gv.ravel()),
        workspace=np.stack([lo - 0.01, hi + 0.01]),
    )


def errors_mm(graph: ExtractedGraph, scene: Scene, cols: int = 8) -> tuple[float, float]:
    """Mean and max node error [mm]; columns flipped when the jaw axis came out reversed."""
    truth = scene.truth
    if float(np.dot(graph.stats.jaw_axes[0], scene.axis)) < 0:
        truth = truth.reshape(-1, cols, 3)[:, ::-1].reshape(-1, 3)
    err = np.linalg.norm(graph.positions - truth, axis=1)
    return float(err.mean() * 1e3), float(err.max() * 1e3)


def _check_accuracy(
    graph: ExtractedGraph,
    scene: Scene,
    label: str,
    record_property: RecordProperty | None = None,
    cols: int = 8,
) -> None:
    mean, peak = errors_mm(graph, scene, cols)
    figures = (
        f"{label}: node error mean {mean:.2f} mm, max {peak:.2f} mm "
        f"(limits {MEAN_LIMIT * 1e3:.0f} / {MAX_LIMIT * 1e3:.0f} mm)"
    )
    print(figures)
    if record_property is not None:
        record_property("node_error_mean_mm", round(mean, 3))
        record_property("node_error_max_mm", round(peak, 3))
    assert graph.valid.all(), f"{figures}; invalid nodes {np.flatnonzero(~graph.valid)}"
    assert mean < MEAN_LIMIT * 1e3, figures
    assert peak < MAX_LIMIT * 1e3, figures


SHAPES = ["flat", "sagging", "draped"]
ACCURACY = "noise 2 mm, outliers 5 %, hole r 20 mm, limits mean 3 mm max 8 mm"


# --------------------------------------------------------------------------------------------
# Accuracy


@pytest.mark.parametrize("shape", SHAPES, ids=[f"{s}, {ACCURACY}" for s in SHAPES])
def test_accuracy_with_known_jaw(shape: str, record_property: RecordProperty) -> None:
    rot = _rotation((0.2, -0.1, 0.3, 0.9))
    scene = make_scene(shape, rotation=rot)
    graph = graph_from_cloud(
        scene.cloud,
        GripperPose(scene.a),
        GripperPose(scene.b),
        jaw_width=CLOTH,
        jaw_axis=scene.axis,
        workspace=scene.workspace,
        where=WHERE,
    )
    assert not graph.estimated_jaw
    assert graph.positions.shape == (64, 3) and graph.positions.dtype == np.float32
    np.testing.assert_allclose(graph.positions[:8], scene.truth[:8], atol=1e-6)
    np.testing.assert_allclose(graph.positions[-8:], scene.truth[-8:], atol=1e-6)
    _check_accuracy(graph, scene, f"{shape}, known jaw", record_property)


@pytest.mark.parametrize("shape", SHAPES, ids=[f"{s}, {ACCURACY}" for s in SHAPES])
def test_accuracy_with_estimated_jaw(shape: str, record_property: RecordProperty) -> None:
    scene = make_scene(shape, seed=3, rotation=_rotation((-0.3, 0.1, 0.2, 0.9)))
    graph = graph_from_cloud(
        scene.cloud,
        GripperPose(scene.a),
        GripperPose(scene.b),
        workspace=scene.workspace,
        where=WHERE,
    )
    assert graph.estimated_jaw
    assert abs(abs(float(np.dot(graph.stats.jaw_axes[0], scene.axis))) - 1) < 1e-3
    assert all(abs(w - CLOTH) < 0.01 for w in graph.stats.jaw_width_m), graph.stats.jaw_width_m
    _check_accuracy(graph, scene, f"{shape}, estimated jaw", record_property)


def test_known_width_with_estimated_axis_is_flagged() -> None:
    scene = make_scene("draped", seed=5, rotation=_rotation((0.0, 0.3, 0.1, 0.9)))
    graph = graph_from_cloud(
        scene.cloud,
        GripperPose(scene.a),
        GripperPose(scene.b),
        jaw_width=CLOTH,
        workspace=scene.workspace,
        where=WHERE,
    )
    assert graph.estimated_jaw and graph.stats.jaw_width_m == (CLOTH, CLOTH)
    _check_accuracy(graph, scene, "draped, jaw width known, axis estimated")


@settings(
    max_examples=12,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    database=None,
    derandomize=True,
)
@given(
    shape=st.sampled_from(SHAPES),
    q=st.tuples(*[st.floats(-1, 1) for _ in range(4)]).filter(
        lambda q: sum(c * c for c in q) > 0.1
    ),
    rows=st.integers(3, 10),
    cols=st.integers(3, 10),
    seed=st.integers(0, 2**16),
)
def test_accuracy_over_poses_and_grid_sizes(
    shape: str, q: tuple[float, float, float, float], rows: int, cols: int, seed: int
) -> None:
    scene = make_scene(shape, seed=seed, rotation=_rotation(q), rows=rows, cols=cols)
    graph = graph_from_cloud(
        scene.cloud,
        GripperPose(scene.a),
        GripperPose(scene.b),
        rows=rows,
        cols=cols,
        jaw_width=CLOTH,
        jaw_axis=scene.axis,
        workspace=scene.workspace,
        where=WHERE,
    )
    assert graph.positions.shape == (rows * cols, 3)
    _check_accuracy(graph, scene, f"{shape} {rows}x{cols}", cols=cols)


def test_jaw_axis_from_gripper_rotations() -> None:
    rot = _rotation((0.1, 0.2, -0.1, 0.95))
    scene = make_scene("sagging", rotation=rot)
    # Gripper frames whose local x axis is the jaw; B faces A, so its x points the other way.
    qa = np.array([0.0, 0.0, math.sin(0.2), math.cos(0.2)])
    ra = quat_to_matrix(qa)
    local = ra.T @ scene.axis
    flip = np.array([*(math.sin(math.pi / 2) * (ra.T @ rot @ [0, 0, 1.0])), 0.0])
    qb = _quat_multiply(qa, flip)
    graph = graph_from_cloud(
        scene.cloud,
        GripperPose(scene.a, qa),
        GripperPose(scene.b, qb),
        jaw_width=CLOTH,
        jaw_axis_local=local,
        workspace=scene.workspace,
        where=WHERE,
    )
    assert not graph.estimated_jaw
    np.testing.assert_allclose(graph.stats.jaw_axes[0], scene.axis, atol=1e-9)
    np.testing.assert_allclose(graph.stats.jaw_axes[1], scene.axis, atol=1e-9)
    _check_accuracy(graph, scene, "sagging, jaw axis from rotations")


def _quat_multiply(p: F64, q: F64) -> F64:
    px, py, pz, pw = p
    qx, qy, qz, qw = q
    return np.array(
        [
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
            pw * qw - px * qx - py * qy - pz * qz,
        ]
    )


def test_gripper_pose_from_transforms() -> None:
    series = TransformSeries(
        "world",
        "gripper_a",
        np.array([0, 10]),
        np.array([[0, 0, 0], [1, 2, 3.0]]),
        np.array([[0, 0, 0, 1], [0, 0, 1, 0.0]]),
    )
    pose = GripperPose.at(series, 15)
    assert pose.position.tolist() == [1, 2, 3]
    assert pose.rotation is not None and pose.rotation.tolist() == [0, 0, 1, 0]
    with pytest.raises(InputError, match=r"No transform world -> gripper_a .* t = -1 ns"):
        GripperPose.at(series, -1)


# --------------------------------------------------------------------------------------------
# Behaviour


def _extract(
    scene: Scene, cloud: NDArray[np.float32] | None = None, **kw: object
) -> ExtractedGraph:
    """The graph of the scene's cloud (or of ``cloud``, a part of it) with its known jaws."""
    args: dict[str, object] = {
        "jaw_width": CLOTH,
        "jaw_axis": scene.axis,
        "workspace": scene.workspace,
        "where": WHERE,
    }
    args.update(kw)
    points = scene.cloud if cloud is None else cloud
    return graph_from_cloud(points, GripperPose(scene.a), GripperPose(scene.b), **args)  # type: ignore[arg-type]


def _column_error(graph: ExtractedGraph, scene: Scene, col: int) -> tuple[F64, F64]:
    """Each node's error in column ``col`` [m], and how far the true cloth there sags from the
    straight line between the jaws [m]."""
    err = np.linalg.norm(graph.positions - scene.truth, axis=1).reshape(8, 8)[:, col]
    truth = scene.truth.reshape(8, 8, 3)[:, col]
    line = np.linspace(truth[0], truth[-1], 8)
    return err, np.linalg.norm(line - truth, axis=1)


def test_is_deterministic_and_reports_its_stages() -> None:
    scene = make_scene("draped", points=20_000)
    one, two = _extract(scene), _extract(scene)
    assert one.positions.tobytes() == two.positions.tobytes()
    s = one.stats
    assert s.points_in == len(scene.cloud)
    assert s.downsampled and s.points_cropped > Preprocess().max_points >= s.points_used
    assert len(s.slab_points) == 8 and min(s.slab_points) >= 100
    assert all(r < 3 * NOISE for r in s.slab_rms_m)


def test_small_cloud_is_not_downsampled() -> None:
    scene = make_scene("flat", points=4000, outliers=0.0)
    graph = _extract(scene)
    assert not graph.stats.downsampled
    _check_accuracy(graph, scene, "flat, 4000 points")


def test_nan_points_are_dropped_like_points_outside_the_workspace() -> None:
    scene = make_scene("flat")
    cloud = scene.cloud.copy()
    cloud[::7] = np.nan
    graph = _extract(scene, cloud)
    assert graph.stats.points_cropped < len(cloud) * 6 / 7 + 1
    _check_accuracy(graph, scene, "flat, NaN points")


def test_slab_with_too_few_points_marks_its_interior_nodes_invalid() -> None:
    scene = make_scene("sagging", hole=None, outliers=0.0)
    local_v = (scene.cloud - scene.a) @ scene.axis
    cloud = scene.cloud[local_v < CLOTH / 2 - 0.02]  # cut away the strip of column 7
    graph = _extract(scene, cloud)
    valid = graph.valid.reshape(8, 8)
    assert not valid[1:-1, 7].any() and valid[:, :7].all() and valid[[0, -1], 7].all()
    assert graph.stats.slab_points[7] == 0 and math.isnan(graph.stats.slab_rms_m[7])
    assert np.isfinite(graph.positions).all()
    # its nodes follow the sag of column 6 (the cloth sags alike across the jaw), not the line
    err, sag = _column_error(graph, scene, 7)
    assert sag.max() > 0.03 and err.max() < MAX_LIMIT, (sag, err)


def test_a_slab_without_points_borrows_from_both_neighbours() -> None:
    from edopipe.preprocess.slabs import _borrowed

    a, b = np.array([1.0, 0.0]), np.array([3.0, 2.0])
    out = _borrowed([None, a, None, None, b, None])
    want = [a, a, a + (b - a) / 3, a + 2 * (b - a) / 3, b, b]
    np.testing.assert_allclose(np.stack(out), want)  # type: ignore[arg-type]
    assert _borrowed([None, None]) == [None, None]


def test_nodes_far_from_a_slab_s_points_stay_near_the_cloth() -> None:
    # Column 3's slab keeps only the points of its first fifth: a degree-5 curve through them
    # runs anywhere beyond; the nodes past the gap lie between the valid ones instead.
    scene = make_scene("sagging", hole=None, outliers=0.0)
    local = scene.cloud - scene.a
    v = local @ scene.axis
    along = (scene.b - scene.a) / np.linalg.norm(scene.b - scene.a)
    u = local @ along / np.linalg.norm(scene.b - scene.a)
    spacing = CLOTH / 7
    in_col3 = np.abs(v - (-CLOTH / 2 + 3 * spacing)) < spacing / 4
    cloud = scene.cloud[~in_col3 | (u < 0.2)]
    graph = _extract(scene, cloud)
    valid = graph.valid.reshape(8, 8)
    assert not valid[2:-1, 3].all() and valid[:, [0, 1, 5, 6, 7]].all(), valid
    err, sag = _column_error(graph, scene, 3)
    assert err.max() < MAX_LIMIT < sag.max(), (err, sag)  # as its neighbours sag


def test_nodes_inside_a_wide_gap_are_invalid() -> None:
    scene = make_scene("flat", hole=(0.1, 0.0, 0.05), outliers=0.0)
    graph = _extract(scene)
    valid = graph.valid.reshape(8, 8)
    assert not valid[3:5, 3:5].any(), valid
    assert valid[[0, 1, 6, 7]].all() and valid[:, [0, 7]].all()


def test_transform_points_moves_a_camera_cloud_into_the_world() -> None:
    scene = make_scene("sagging", points=10_000)
    cam_to_world = np.eye(4)
    cam_to_world[:3, :3] = _rotation((0.5, -0.5, 0.5, 0.5))
    cam_to_world[:3, 3] = [0.1, 0.2, 1.0]
    in_camera = transform_points(scene.cloud, np.linalg.inv(cam_to_world))
    back = transform_points(in_camera, cam_to_world)
    assert back.dtype == np.float32 and back.shape == scene.cloud.shape
    np.testing.assert_allclose(back, scene.cloud, atol=1e-6)
    graph = _extract(scene, back)
    _check_accuracy(graph, scene, "sagging, through a camera frame")
    with pytest.raises(ValueError, match=r"finite 4x4 homogeneous transform"):
        transform_points(scene.cloud, np.eye(3))
    with pytest.raises(ValueError, match=r"shape \(P, 3\)"):
        transform_points(np.zeros((4, 2)), np.eye(4))


# --------------------------------------------------------------------------------------------
# Errors


@pytest.fixture(scope="module")
def scene() -> Scene:
    return make_scene("flat", points=5000)


def test_error_empty_cloud(scene: Scene) -> None:
    with pytest.raises(GraphExtractionError, match=rf"^{WHERE}: the point cloud is empty"):
        _extract(Scene(np.zeros((0, 3), np.float32), *list(vars(scene).values())[1:]))


def test_error_cloud_outside_workspace(scene: Scene) -> None:
    box = scene.workspace + 5.0
    with pytest.raises(
        GraphExtractionError,
        match=rf"^{WHERE}: none of the \d+ cloud points lies inside the workspace box .* "
        "check the camera-to-world transform",
    ):
        _extract(scene, workspace=box)


def test_error_far_too_sparse_cloud(scene: Scene) -> None:
    sparse = Scene(scene.cloud[:50], scene.a, scene.b, scene.axis, scene.truth, scene.workspace)
    with pytest.raises(
        GraphExtractionError, match=rf"^{WHERE}: the cloud is far too sparse .* 80 that half"
    ):
        _extract(sparse)


def test_error_too_few_slabs_names_the_slabs(scene: Scene) -> None:
    local_v = (scene.cloud - scene.a) @ scene.axis
    strip = scene.cloud[np.abs(local_v) < 0.02]  # only the middle two slabs keep points
    with pytest.raises(
        GraphExtractionError,
        match=rf"^{WHERE}: .* only 2 of 8 slabs hold at least 20 points \(slab 0: 0, .*slab 3: "
        r"\d+, .*slab 7: 0\)",
    ):
        graph_from_cloud(
            strip,
            GripperPose(scene.a),
            GripperPose(scene.b),
            jaw_width=CLOTH,
            jaw_axis=scene.axis,
            workspace=scene.workspace,
            where=WHERE,
        )


@pytest.mark.parametrize("missing", ["A", "B"])
def test_error_gripper_missing(scene: Scene, missing: str) -> None:
    a = None if missing == "A" else GripperPose(scene.a)
    b = None if missing == "B" else GripperPose(scene.b)
    with pytest.raises(
        GraphExtractionError,
        match=rf"^{WHERE}: gripper {missing} was not found, .* transforms include both grippers",
    ):
        graph_from_cloud(scene.cloud, a, b, jaw_width=CLOTH, where=WHERE)


def test_error_grippers_coincide(scene: Scene) -> None:
    with pytest.raises(GraphExtractionError, match=rf"^{WHERE}: grippers A and B coincide"):
        graph_from_cloud(
            scene.cloud, GripperPose(scene.a), GripperPose(scene.a + 1e-4), where=WHERE
        )


def test_error_gripper_not_finite(scene: Scene) -> None:
    with pytest.raises(GraphExtractionError, match=rf"^{WHERE}: the position of gripper B is not"):
        graph_from_cloud(
            scene.cloud, GripperPose(scene.a), GripperPose(np.array([np.nan, 0, 0])), where=WHERE
        )


def test_error_jaw_axis_along_the_span(scene: Scene) -> None:
    with pytest.raises(
        GraphExtractionError, match=rf"^{WHERE}: the jaw axis of gripper A is nearly parallel"
    ):
        _extract(scene, jaw_axis=scene.b - scene.a)


def test_error_jaw_cannot_be_estimated(scene: Scene) -> None:
    far = scene.cloud[(scene.cloud - scene.a) @ (scene.b - scene.a) > 0.3 * CLOTH**2]
    with pytest.raises(
        GraphExtractionError,
        match=rf"^{WHERE}: the jaw axis of gripper A cannot be estimated: only 0 cloud points "
        r"lie next to it; give the jaw axis",
    ):
        graph_from_cloud(
            far, GripperPose(scene.a), GripperPose(scene.b), workspace=scene.workspace, where=WHERE
        )
    with pytest.raises(
        GraphExtractionError, match=rf"^{WHERE}: the jaw width at gripper A cannot be estimated"
    ):
        graph_from_cloud(
            far,
            GripperPose(scene.a),
            GripperPose(scene.b),
            jaw_axis=scene.axis,
            workspace=scene.workspace,
            where=WHERE,
        )


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"rows": 1}, r"at least 2 rows and 2 columns, not 1 x 8"),
        ({"degree": 1}, r"curve degree must be at least 2"),
        ({"jaw_width": -0.1}, r"jaw width must be a positive number of metres, not -0.1"),
        ({"jaw_axis": [0, 0, 0]}, r"jaw axis must be a finite non-zero vector"),
        ({"slab": 0.0}, r"slab thickness must be a positive number of metres, not 0.0"),
        ({"workspace": [[0, 0, 0], [0, 1, 1]]}, r"workspace must be a box .* with min < max"),
    ],
)
def test_error_bad_parameters(scene: Scene, kw: dict[str, object], match: str) -> None:
    with pytest.raises(GraphExtractionError, match=rf"^{WHERE}: .*{match}"):
        _extract(scene, **kw)


def test_error_bad_local_jaw_axis(scene: Scene) -> None:
    q = np.array([0, 0, 0, 1.0])
    with pytest.raises(
        GraphExtractionError,
        match=rf"^{WHERE}: the jaw axis in the gripper frame must be a finite non-zero vector",
    ):
        graph_from_cloud(
            scene.cloud,
            GripperPose(scene.a, q),
            GripperPose(scene.b, q),
            jaw_axis_local=[0, 0, np.nan],
            where=WHERE,
        )


def test_error_bad_cloud_shape(scene: Scene) -> None:
    with pytest.raises(GraphExtractionError, match=rf"^{WHERE}: the point cloud must have shape"):
        graph_from_cloud(np.zeros((5, 2)), GripperPose(scene.a), GripperPose(scene.b), where=WHERE)


def test_errors_are_input_errors() -> None:
    assert issubclass(GraphExtractionError, InputError)
