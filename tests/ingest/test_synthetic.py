"""The realistic recording sets of edopipe.ingest.synthetic: layout, bags, clouds, physics,
graphs."""

from __future__ import annotations

import tomllib
from collections import defaultdict
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.interfaces import QosDurability
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from edopipe.core.series import quat_to_matrix
from edopipe.errors import OutputExistsError, UsageError
from edopipe.ingest import textiles
from edopipe.ingest.synthetic import RealSampleSet, RealSpec, write_real_samples
from edopipe.ingest.textiles import SMALL, spec_of_header
from edopipe.preprocess.graphs import GripperPose, graph_from_cloud, transform_points
from edopipe.sim.sensors import D435

TS = get_typestore(Stores.ROS2_HUMBLE)
TINY = RealSpec(textiles=1, levels=3, level_seconds=0.2, pull_seconds=1.0, points=300)
OPTICAL = "camera_depth_optical_frame"


@pytest.fixture(scope="module")
def small_set(tmp_path_factory: pytest.TempPathFactory) -> RealSampleSet:
    return write_real_samples(tmp_path_factory.mktemp("real") / "set", small=True, textiles=3)


def _ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _matrix(tf: Any) -> np.ndarray:
    m = np.eye(4)
    q, t = tf.transform.rotation, tf.transform.translation
    m[:3, :3] = quat_to_matrix(np.array([q.x, q.y, q.z, q.w]))
    m[:3, 3] = (t.x, t.y, t.z)
    return m


class Bag:
    """Every message of a rosbag2, deserialised: by topic, in bag order, with connections."""

    def __init__(self, path: Path) -> None:
        self.msgs: dict[str, list[Any]] = defaultdict(list)
        self.logs: dict[str, list[int]] = defaultdict(list)
        with Reader(path) as r:
            self.conns = {c.topic: c for c in r.connections}
            for c, t, raw in r.messages():
                self.msgs[c.topic].append(TS.deserialize_cdr(raw, c.msgtype))
                self.logs[c.topic].append(t)

    def stamps(self, topic: str) -> np.ndarray:
        heads = [m.transforms[0].header if topic == "/tf" else m.header for m in self.msgs[topic]]
        return np.array([_ns(h.stamp) for h in heads], np.int64)

    def static(self) -> dict[tuple[str, str], np.ndarray]:
        (msg,) = self.msgs["/tf_static"]
        return {(t.header.frame_id, t.child_frame_id): _matrix(t) for t in msg.transforms}

    def grippers(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        k = int(np.searchsorted(self.stamps("/tf"), t_ns, side="right")) - 1
        tfs = {t.child_frame_id: _matrix(t) for t in self.msgs["/tf"][k].transforms}
        return tfs["left_tool"][:3, 3], tfs["right_tool"][:3, 3]


def _points(cloud: Any) -> np.ndarray:
    """x, y, z of every point (NaN included) through a strided view of the padded layout."""
    n = cloud.width * cloud.height
    data = np.asarray(cloud.data, np.uint8)
    return np.ndarray((n, 3), "<f4", buffer=data, strides=(cloud.point_step, 4)).copy()


def _world(bag: Bag, cloud: Any) -> np.ndarray:
    """The finite points of a cloud in base_link, through the camera's static chain."""
    static = bag.static()
    camera = static[("base_link", "camera_link")] @ static[("camera_link", OPTICAL)]
    pts = _points(cloud)
    return transform_points(pts[np.isfinite(pts).all(axis=1)], camera)


def test_manifest_lists_every_bag_with_frames_properties_and_actions(
    small_set: RealSampleSet,
) -> None:
    m = tomllib.loads(small_set.manifest.read_text(encoding="utf-8"))
    sensor = m["defaults"]["sensor"]
    assert sensor["world_frame"] == "base_link"
    assert (sensor["gripper_a_frame"], sensor["gripper_b_frame"]) == ("left_tool", "right_tool")
    assert sensor["jaw_width"] == textiles.JAW_WIDTH and sensor["jaw_axis"] == "x"
    entries = {e["recording"]: e for e in m["recording"]}
    folders = {p.name for p in small_set.root.iterdir() if p.is_dir()}
    assert set(entries) == folders == {f"t0{i}-{e}" for i in (1, 2, 3) for e in ("pull", "bandage")}
    for name, e in entries.items():
        sid, env = name.split("-")
        assert (e["sample_id"], e["environment"]) == (sid, env)
        assert e["textile"]["material"]
        assert ("physical" in e) == (sid != "t03"), "the last textile lacks ground truth"
        if env == "bandage":
            assert e["action"] == {"topic": "/bandage/force_cmd", "field": "data", "unit": "N"}
        else:
            assert e["action"] == {"from": "tf", "measure": "separation"}
    t01 = entries["t01-pull"]["physical"]
    tex = small_set.textiles[0]
    assert t01 == {"elastic_stiffness": tex.elastic_stiffness, "bending": tex.bending}
    assert 10 <= tex.elastic_stiffness <= 46 and 0.01 <= tex.bending <= 5.01
    assert small_set.bytes == sum(
        f.stat().st_size for f in small_set.root.rglob("*") if f.is_file()
    )


@pytest.mark.parametrize("env", ["pull", "bandage"])
def test_bags_hold_the_promised_topics_types_rates_and_frames(
    small_set: RealSampleSet, env: str
) -> None:
    bag = Bag(small_set.root / f"t01-{env}")
    types = {
        "/camera/depth/points": "sensor_msgs/msg/PointCloud2",
        "/ft_a/wrench": "geometry_msgs/msg/WrenchStamped",
        "/ft_b/wrench": "geometry_msgs/msg/WrenchStamped",
        "/tf": "tf2_msgs/msg/TFMessage",
        "/tf_static": "tf2_msgs/msg/TFMessage",
    }
    if env == "bandage":
        types["/bandage/force_cmd"] = "std_msgs/msg/Float64"
    assert {t: c.msgtype for t, c in bag.conns.items()} == types
    for topic, hz in (("/camera/depth/points", 10), ("/ft_a/wrench", 500), ("/tf", 100)):
        period = np.diff(bag.stamps(topic))
        assert (period > 0).all()
        assert np.median(period) == pytest.approx(1e9 / hz, rel=1e-3)
        assert (np.diff(bag.logs[topic]) >= 0).all()  # the bag is in log-time order
    assert bag.logs["/tf_static"] == [min(min(v) for v in bag.logs.values())]
    (qos,) = bag.conns["/tf_static"].ext.offered_qos_profiles
    assert qos.durability == QosDurability.TRANSIENT_LOCAL
    assert set(bag.static()) == {
        ("base_link", "camera_link"),
        ("camera_link", OPTICAL),
        ("left_tool", "ft_a"),
        ("right_tool", "ft_b"),
    }
    assert {m.header.frame_id for m in bag.msgs["/camera/depth/points"]} == {OPTICAL}
    assert {m.header.frame_id for m in bag.msgs["/ft_a/wrench"]} == {"ft_a"}
    assert {m.header.frame_id for m in bag.msgs["/ft_b/wrench"]} == {"ft_b"}
    pairs = {(t.header.frame_id, t.child_frame_id) for m in bag.msgs["/tf"] for t in m.transforms}
    assert pairs == {("base_link", "left_tool"), ("base_link", "right_tool")}
    seconds = (bag.stamps("/tf")[-1] - bag.stamps("/tf")[0]) / 1e9
    a0, b0 = bag.grippers(bag.stamps("/tf")[0])
    a1, b1 = bag.grippers(bag.stamps("/tf")[-1])
    if env == "pull":
        assert 2.0 <= seconds <= 5.0
        growth = np.linalg.norm(a1 - b1) - np.linalg.norm(a0 - b0)
        assert 0.01 <= growth <= 0.03  # the grippers separate by 1-3 cm
    else:
        cmd = np.array([m.data for m in bag.msgs["/bandage/force_cmd"]])
        assert np.median(np.diff(np.array(bag.logs["/bandage/force_cmd"]))) == 50_000_000
        levels = np.unique(cmd)
        assert len(levels) == 30 and levels[0] == 0.0 and levels[-1] == pytest.approx(1.0)
        assert (np.diff(cmd) >= 0).all()  # a staircase
        assert 5.0 <= seconds <= 20.0
        assert a1[2] < a0[2] and b1[2] < b0[2]  # pulled down over the arm


def test_clouds_are_padded_organised_noisy_and_hold_nans(small_set: RealSampleSet) -> None:
    bag = Bag(small_set.root / "t01-pull")
    cloud = bag.msgs["/camera/depth/points"][0]
    fields = [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields]
    assert fields == [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("rgb", 16, 7, 1)]
    assert cloud.point_step == 32 and cloud.row_step == 32 * cloud.width
    assert cloud.height > 1 and not cloud.is_dense and not cloud.is_bigendian
    raw = np.asarray(cloud.data, np.uint8).reshape(-1, 32)
    assert not raw[:, 12:16].any() and not raw[:, 20:].any()  # padding, zeroed
    pts = _points(cloud)
    nan = np.isnan(pts).any(axis=1)
    assert 0.01 < nan.mean() < 0.08 and np.isnan(pts[nan]).all()
    assert (pts[~nan, 2] > 0.3).all()  # optical frame: z is the depth ahead of the camera
    world = _world(bag, cloud)
    on_table = world[:, 2] < 0.05
    table = world[on_table]
    # The rig camera's depth noise (edopipe.sim.sensors.D435): RMS z^2 x 3.8 mm along each ray,
    # whose world z component is what the flat table shows.
    static = bag.static()
    rot = (static[("base_link", "camera_link")] @ static[("camera_link", OPTICAL)])[:3, :3]
    seen = pts[~nan][on_table].astype(np.float64)
    depth = seen[:, 2]
    along_z = (seen / depth[:, None]) @ rot.T[:, 2]
    expected = float(np.sqrt(np.mean((D435.depth_noise_at_1m * depth**2 * along_z) ** 2)))
    assert len(table) > 200 and 0.8 * expected < float(np.std(table[:, 2])) < 1.25 * expected
    a, b = bag.grippers(_ns(cloud.header.stamp))
    lo, hi = (
        np.minimum(a, b) - np.array([0.1, 0, 0.05]),
        np.maximum(a, b) + np.array([0.1, 0, 0.01]),
    )
    cloth = ((world > lo) & (world < hi)).all(axis=1)
    assert 1000 < cloth.sum() < 4000  # small=True: about 2000 points on the cloth
    # The camera looks down at the cloth from 35-45 degrees off the vertical.
    forward = (static[("base_link", "camera_link")] @ static[("camera_link", OPTICAL)])[:3, 2]
    assert 35 <= np.degrees(np.arccos(-forward[2])) <= 45


@pytest.mark.parametrize("env", ["pull", "bandage"])
def test_graph_extraction_finds_a_valid_grid(small_set: RealSampleSet, env: str) -> None:
    bag = Bag(small_set.root / f"t01-{env}")
    clouds = bag.msgs["/camera/depth/points"]
    k = len(clouds) * 2 // 3
    t_ns = _ns(clouds[k].header.stamp)
    a, b = bag.grippers(t_ns)
    g = graph_from_cloud(
        _world(bag, clouds[k]),
        GripperPose(a),
        GripperPose(b),
        jaw_width=textiles.JAW_WIDTH,
        jaw_axis=[1.0, 0.0, 0.0],
        where=f"t01-{env}",
    )
    assert g.positions.shape == (64, 3) and g.valid.all() and not g.estimated_jaw
    assert all(n >= 20 for n in g.stats.slab_points)
    nodes = g.positions.reshape(8, 8, 3)
    assert np.allclose(nodes[0].mean(axis=0), a, atol=1e-4)
    assert np.allclose(nodes[7].mean(axis=0), b, atol=1e-4)
    # Every node lies on the generator's own cloth surface at that time, within a few mm.
    spec, tex = small_set.spec, small_set.textiles[0]
    motion = textiles.pull_motion if env == "pull" else textiles.bandage_motion
    t0 = bag.stamps("/tf")[0]
    m = motion(tex, spec, np.array([(t_ns - t0) / 1e9]))
    truth = textiles.cloth_points(env, tex, m, 0, 201, 0.0)
    gap = np.min(np.linalg.norm(truth[None, :, :] - g.positions[:, None, :], axis=2), axis=1)
    assert float(np.mean(gap)) < 0.003 and float(np.max(gap)) < 0.008
    if env == "bandage":
        assert nodes[3:5, :, 2].mean() > a[2] + 0.04  # draped over the arm, above the grippers


def test_response_depends_on_the_textile(small_set: RealSampleSet) -> None:
    by_k = sorted(small_set.textiles, key=lambda t: t.elastic_stiffness)
    soft, stiff = by_k[0], by_k[-1]
    assert stiff.elastic_stiffness > soft.elastic_stiffness

    def sink(t: textiles.Textile) -> float:
        bag = Bag(small_set.root / f"{t.sample_id}-bandage")
        stamps = bag.stamps("/tf")
        return float(bag.grippers(stamps[0])[0][2] - bag.grippers(stamps[-1])[0][2])

    def pulled(t: textiles.Textile, sensor: str = "a") -> float:
        """How much the pull along tool z (towards the other gripper) grew over the pull: the
        sensor's per-recording bias (edopipe.sim.sensors.HEX_E) cancels."""
        msgs = Bag(small_set.root / f"{t.sample_id}-pull").msgs[f"/ft_{sensor}/wrench"]
        z = np.array([m.wrench.force.z for m in msgs])
        return float(np.mean(z[-50:]) - np.mean(z[:50]))

    assert 0 < sink(stiff) < 0.7 * sink(soft), "the stiffer cloth stretches less under 1 N"
    assert abs(pulled(stiff)) > 1.5 * abs(pulled(soft)), "and pulls back harder in the pull"
    # Gripper B is mirrored (tool z points the other way in the world), its reading alike.
    assert pulled(stiff, "b") == pytest.approx(pulled(stiff), rel=0.2)


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path: Path) -> None:
    def files(root: Path) -> dict[str, bytes]:
        return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}

    a = write_real_samples(tmp_path / "a", TINY).root
    b = write_real_samples(tmp_path / "b", TINY).root
    c = write_real_samples(tmp_path / "c", TINY, seed=1).root
    fa, fb, fc = files(a), files(b), files(c)
    assert (
        set(fa)
        == set(fb)
        == set(fc)
        == {
            "manifest.toml",
            *(
                f"t01-{e}/{n}"
                for e in ("pull", "bandage")
                for n in ("metadata.yaml", f"t01-{e}.mcap")
            ),
        }
    )
    assert fa == fb
    assert fa["t01-pull/t01-pull.mcap"] != fc["t01-pull/t01-pull.mcap"]
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # no partial folder left


def test_a_sensor_seed_records_the_same_set_again_through_other_sensor_noise(
    tmp_path: Path,
) -> None:
    a = write_real_samples(tmp_path / "a", TINY)
    b = write_real_samples(tmp_path / "b", TINY, sensor_seed=5)
    assert a.textiles == b.textiles  # the same textiles
    head = b.manifest.read_text().splitlines()[0]
    assert head.endswith('"sensor_seed": 5}:') and spec_of_header(head) == b.spec
    for env in ("pull", "bandage"):
        one, two = Bag(a.root / f"t01-{env}"), Bag(b.root / f"t01-{env}")
        for topic in one.msgs:  # the same stamps, log times and motion of every message
            assert one.logs[topic] == two.logs[topic]
        assert [_matrix(m.transforms[0]).tolist() for m in one.msgs["/tf"]] == [
            _matrix(m.transforms[0]).tolist() for m in two.msgs["/tf"]
        ]
        # the camera and the F/T sensors drew again: the cloth's points move by the depth
        # noise (millimetres), not by a new cloth; the wrenches by the sensor's noise
        p1, p2 = (_points(bag.msgs["/camera/depth/points"][-1]) for bag in (one, two))
        both = np.isfinite(p1).all(axis=1) & np.isfinite(p2).all(axis=1)
        moved = np.linalg.norm(p1[both] - p2[both], axis=1)
        assert 0.0005 < float(np.median(moved)) < 0.01
        f1, f2 = (
            np.array([[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z] for m in bag.msgs[
                "/ft_a/wrench"]])
            for bag in (one, two)
        )  # fmt: skip
        assert not np.array_equal(f1, f2) and float(np.abs(f1 - f2).mean()) < 0.5
    with pytest.raises(UsageError, match="sensor_seed must be a non-negative integer"):
        write_real_samples(tmp_path / "x", TINY, sensor_seed=-1)


@pytest.mark.parametrize(
    "spec",
    [
        RealSpec(),
        RealSpec(textiles=40, seed=1),
        TINY,
        replace(TINY, sensor_seed=3, storage="sqlite3", compress=False),
        replace(TINY, without_properties=("t01",), wrench_topics=("/a/ft", "/b/ft")),
    ],
)
def test_a_manifest_s_first_line_names_the_spec_that_wrote_the_set(spec: RealSpec) -> None:
    head = textiles.spec_header(spec)
    assert textiles.spec_of_header(head) == spec
    if spec == RealSpec(textiles=40, seed=1):  # the defaults name only the size and the seed
        assert head == "# 40 textiles from edopipe.ingest.synthetic.write_real_samples, seed 1:"


def test_a_manifest_not_written_by_samples_real_names_no_spec() -> None:
    assert textiles.spec_of_header("# recordings of the lab's rig, 2026-05-01") is None
    line = "# 4 textiles from edopipe.ingest.synthetic.write_real_samples, seed 0, spec "
    assert textiles.spec_of_header(line + '{"colour_depth": 8}:') is None  # an unknown field
    assert textiles.spec_of_header(line + "{not json}:") is None


def test_sqlite3_storage_and_options(tmp_path: Path) -> None:
    s = write_real_samples(tmp_path / "s", TINY, storage="sqlite3", without_properties=[])
    assert sorted(p.name for p in (s.root / "t01-bandage").iterdir()) == [
        "metadata.yaml",
        "t01-bandage.db3",
    ]
    bag = Bag(s.root / "t01-bandage")
    assert len(bag.msgs["/camera/depth/points"]) == 5 and len(bag.msgs["/bandage/force_cmd"]) == 12
    assert "physical" in tomllib.loads(s.manifest.read_text())["recording"][0]


def test_refuses_to_overwrite_and_checks_arguments(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    write_real_samples(tmp_path / "empty", TINY)  # an empty folder is fine
    with pytest.raises(OutputExistsError, match="not empty"):
        write_real_samples(tmp_path / "empty", TINY)
    with pytest.raises(UsageError, match="storage"):
        write_real_samples(tmp_path / "x", TINY, storage="rosbag1")
    with pytest.raises(UsageError, match="without_properties"):
        write_real_samples(tmp_path / "x", TINY, without_properties=["t07"])
    assert not (tmp_path / "x").exists()


def test_cli_writes_a_set_and_names_the_next_command(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from edopipe.cli.app import main

    assert main(["samples", "real", "--help"]) == 0
    assert "Example: edopipe samples real data/recordings/try --textiles 4" in (
        capsys.readouterr().out
    )
    target = tmp_path / "try"
    assert main(["samples", "real", str(target), "--textiles", "1", "--seed", "3", "--small"]) == 0
    text = capsys.readouterr().out
    assert "2 rosbag2 recordings" in text and "of 1 textile(s)" in text
    assert f"next: edopipe ingest {target}/* --manifest {target}/manifest.toml --out" in text
    assert sorted(p.name for p in target.iterdir()) == ["manifest.toml", "t01-bandage", "t01-pull"]
    assert "seed 3" in (target / "manifest.toml").read_text()
    assert main(["samples", "real", str(target)]) == 1  # refuses to overwrite
    assert main(["samples", "real", str(tmp_path / "n"), "--textiles", "0"]) == 2
    again = tmp_path / "again"
    argv = ["samples", "real", str(again), "--textiles", "1", "--seed", "3", "--small"]
    assert main([*argv, "--sensor-seed", "4"]) == 0
    head = (again / "manifest.toml").read_text().splitlines()[0]
    assert spec_of_header(head) == replace(RealSpec(textiles=1, seed=3, sensor_seed=4), **SMALL)
    assert main([*argv[:2], str(tmp_path / "bad"), "--sensor-seed", "-1"]) == 2
    assert "sensor_seed must be a non-negative integer" in capsys.readouterr().err


def test_a_rig_s_own_topic_names_need_no_edit_of_the_pipeline(tmp_path: Path) -> None:
    """The manifest's sensor.wrench_topics names the sensors: the ingest stage, with the
    parameters of pipelines/real-bandage.toml, finds them under other topic names."""
    from edopipe.io import episodes
    from edopipe.pipeline.stages.ingest import ingest_stage
    from edopipe.runtime.builtin import pipelines_dir

    topics = ("/ft_left/wrench", "/ft_right/wrench")
    spec = RealSpec(textiles=1, points=300, levels=4, level_seconds=0.3, pull_seconds=1.5)
    root = tmp_path / "set"
    write_real_samples(root, replace(spec, wrench_topics=topics))
    manifest = tomllib.loads((root / "manifest.toml").read_text())
    assert manifest["defaults"]["sensor"]["wrench_topics"] == {topics[0]: "a", topics[1]: "b"}
    pipeline = tomllib.loads((pipelines_dir() / "real-bandage.toml").read_text())
    params = next(s["params"] for s in pipeline["stages"] if s["stage"] == "ingest")
    assert "wrench_topics" not in params
    ingest_stage([root], tmp_path / "eps", dict(params))
    for path in sorted((tmp_path / "eps").glob("*.mcap")):
        with episodes.open(path) as ep:
            assert {"/wrench/a", "/wrench/b"} <= set(ep.topics), path
