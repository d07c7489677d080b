"""extract-graphs and smooth-forces over real episode files."""

from __future__ import annotations

import io
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from edopipe.core.records import EpisodeMeta
from edopipe.core.series import (
    ActionSeries,
    GraphSeries,
    NodeOrder,
    PointCloud,
    TransformSeries,
    WrenchSeries,
)
from edopipe.errors import InputError, UsageError
from edopipe.io import episodes
from edopipe.io.episodes import (
    SMOOTHED_PREFIX,
    TOPIC_GRAPH,
    TOPIC_GRAPH_MESH,
    TOPIC_MESH,
    hash_record_path,
)
from edopipe.io.mcapinfo import validate
from edopipe.preprocess.forces import PairingError
from edopipe.preprocess.params import ExtractParams, SmoothParams
from edopipe.preprocess.run import PAIRED_PREFIX, extract_episode, run_stage, smooth_episode
from edopipe.sim.grid import SimConfig, grid_from_values
from edopipe.sim.run import simulate
from tests.sim.test_run import TINY

MESH = 15


def sim_episode(path: Path, *, seed: int = 0, wrench_n: int = 400) -> Path:
    """A simulated-looking episode: a 15x15 mesh over 30 levels, two wrenches at 1 kHz."""
    rng = np.random.default_rng(seed)
    levels = 30
    t_graph = (np.arange(levels, dtype=np.int64) + 1) * 10_000_000
    u, v = np.meshgrid(np.linspace(0, 0.3, MESH), np.linspace(0, 0.3, MESH), indexing="ij")
    base = np.stack([u, v, np.zeros_like(u)], -1).reshape(-1, 3)
    pos = np.stack([base + np.array([0, 0, 0.001 * i]) for i in range(levels)])
    mesh = GraphSeries(t_graph, pos, MESH, MESH, node_order=NodeOrder.MESH_VERTEX_ORDER)
    tw = np.arange(wrench_n, dtype=np.int64) * 1_000_000
    wr = [
        WrenchSeries(
            s, f"ft_{s}", tw, rng.normal(size=(wrench_n, 3)), rng.normal(size=(wrench_n, 3))
        )
        for s in ("a", "b")
    ]
    act = ActionSeries(
        "displacement", t_graph, np.linspace(0, 0.1, levels), np.arange(levels), 30, 0.1
    )
    meta = EpisodeMeta(
        "k10-b0.5", "sim", "lift", physical={"elastic_stiffness": 10.0, "bending_stiffness": 0.5}
    )
    return episodes.write(path, meta, wrenches=wr, graphs={"/graph/mesh": mesh}, actions=act)


def test_extract_from_mesh_picks_grid_nodes(tmp_path: Path) -> None:
    src = sim_episode(tmp_path / "in" / "k.lift.mcap")
    dst = tmp_path / "out" / src.name
    assert extract_episode(src, dst, ExtractParams()) == "written"
    with episodes.open(dst) as ep, episodes.open(src) as orig:
        g = ep.graphs()
        mesh = orig.graphs("/graph/mesh")
        assert g.rows == g.cols == 8 and g.positions.shape == (30, 64, 3)
        np.testing.assert_array_equal(g.positions[:, 0], mesh.positions[:, 0])
        np.testing.assert_array_equal(g.positions[:, -1], mesh.positions[:, -1])
        assert set(orig.topics) < set(ep.topics)
        last = ep.meta.lineage[-1]
        assert last["stage"] == "extract-graphs" and last["input_hash"] == orig.content_hash()
    assert hash_record_path(dst).exists()


def test_stage_output_is_byte_deterministic_and_resumable(tmp_path: Path) -> None:
    src = sim_episode(tmp_path / "in" / "k.lift.mcap")
    a, b = tmp_path / "a" / src.name, tmp_path / "b" / src.name
    extract_episode(src, a, ExtractParams())
    extract_episode(src, b, ExtractParams())
    assert a.read_bytes() == b.read_bytes()
    assert extract_episode(src, a, ExtractParams()) == "skipped"
    assert extract_episode(src, a, ExtractParams(rows=6, cols=6)) == "written"
    # A corrupted output is detected and redone.
    data = bytearray(a.read_bytes())
    data[len(data) // 2] ^= 0xFF
    a.write_bytes(bytes(data))
    assert extract_episode(src, a, ExtractParams(rows=6, cols=6)) == "written"


def test_smooth_and_pair(tmp_path: Path) -> None:
    src = sim_episode(tmp_path / "in" / "k.lift.mcap")
    g = tmp_path / "g" / src.name
    extract_episode(src, g, ExtractParams())
    s = tmp_path / "s" / src.name
    assert smooth_episode(g, s, SmoothParams()) == "written"
    with episodes.open(s) as ep:
        raw = ep.wrenches()
        smooth = ep.wrenches("/wrench_smoothed/")
        paired = ep.wrenches(PAIRED_PREFIX)
        assert sorted(raw) == sorted(smooth) == sorted(paired) == ["a", "b"]
        assert raw["a"].force.std() > 2 * smooth["a"].force.std()
        np.testing.assert_array_equal(paired["a"].t_ns, ep.graphs().t_ns)
        lineage = [e["stage"] for e in ep.meta.lineage]
        assert lineage == ["extract-graphs", "smooth-forces"]


def test_pairing_beyond_tolerance_lists_gaps(tmp_path: Path) -> None:
    src = sim_episode(tmp_path / "in" / "k.lift.mcap", wrench_n=150)
    g = tmp_path / "g" / src.name
    extract_episode(src, g, ExtractParams())
    with pytest.raises(PairingError, match="k10-b0.5"):
        smooth_episode(g, tmp_path / "s" / src.name, SmoothParams(pair_tolerance_ms=5))
    assert not (tmp_path / "s" / src.name).exists()


def test_run_stage_skips_broken_input_and_reports(tmp_path: Path) -> None:
    good = sim_episode(tmp_path / "in" / "good.lift.mcap")
    bad = tmp_path / "in" / "bad.lift.mcap"
    bad.write_bytes(good.read_bytes()[:-4000])
    report = run_stage(
        "extract-graphs", [tmp_path / "in"], tmp_path / "out", ExtractParams(), executor="serial"
    )
    assert [p.name for p in report.written] == ["good.lift.mcap"]
    assert report.failed and "bad.lift.mcap" in report.failed[0][1]
    again = run_stage(
        "extract-graphs", [tmp_path / "in"], tmp_path / "out", ExtractParams(), executor="serial"
    )
    assert [p.name for p in again.skipped] == ["good.lift.mcap"]


def _flat_cloud_episode(path: Path) -> Path:
    """A real-looking episode: a flat 0.2 m cloth seen by a camera, grippers on opposite edges."""
    rng = np.random.default_rng(0)
    n = 6000
    x, y = rng.random(n) * 0.2, (rng.random(n) - 0.5) * 0.2
    world = np.stack([x, y, np.full(n, 0.5)], 1) + rng.normal(0, 0.001, (n, 3))
    camera = np.array([0.1, 0.0, 1.0])
    t = np.array([1_000_000, 2_000_000], np.int64)
    clouds = [PointCloud(int(ti), "camera", world - camera) for ti in t]
    q = np.tile([0, 0, 0, 1.0], (2, 1))
    tfs = [
        TransformSeries("world", "gripper_a", t, np.tile([0.0, 0, 0.5], (2, 1)), q),
        TransformSeries("world", "gripper_b", t, np.tile([0.2, 0, 0.5], (2, 1)), q),
        TransformSeries("world", "camera", t, np.tile(camera, (2, 1)), q),
    ]
    meta = EpisodeMeta(
        "t01", "real", "bandage", config={"sensor": {"jaw_width": 0.2, "jaw_axis": [0, 1, 0]}}
    )
    return episodes.write(path, meta, clouds=clouds, transforms=tfs)


def test_extract_from_real_clouds_moves_them_into_the_world_frame(tmp_path: Path) -> None:
    src = _flat_cloud_episode(tmp_path / "in" / "t01.bandage.mcap")
    dst = tmp_path / "out" / src.name
    extract_episode(src, dst, ExtractParams())
    with episodes.open(dst) as ep:
        g = ep.graphs()
    assert g.frame_id == "world" and g.positions.shape == (2, 64, 3)
    assert np.abs(g.positions[..., 2] - 0.5).max() < 0.005
    grid = g.grid[0]
    assert abs(grid[0, 0, 0] - 0.0) < 0.01 and abs(grid[-1, 0, 0] - 0.2) < 0.01


def test_extract_without_gripper_frames_is_an_error(tmp_path: Path) -> None:
    src = _flat_cloud_episode(tmp_path / "in" / "t01.bandage.mcap")
    with pytest.raises(
        InputError,
        match=r"no chain of transforms links world to left, so the grippers cannot be located; "
        r"the episode's frames are: camera, gripper_a, gripper_b, world\. Name the frames",
    ):
        extract_episode(src, tmp_path / "o.mcap", ExtractParams(gripper_a_frame="left"))


def _chained_cloud_episode(path: Path) -> Path:
    """The flat cloth of a rig with its own frame names: the camera behind a chain of links,
    tilted, the grippers named in the episode's sensor configuration (as ingest stores it)."""
    rng = np.random.default_rng(1)
    n = 6000
    x, y = rng.random(n) * 0.2, (rng.random(n) - 0.5) * 0.2
    world = np.stack([x, y, np.full(n, 0.5)], 1) + rng.normal(0, 0.001, (n, 3))
    # base_link -> camera_link: 1 m above the cloth centre; camera_link -> optical: tilted 40°.
    tilt = np.deg2rad(40.0)
    q_tilt = np.array([np.sin(tilt / 2), 0.0, 0.0, np.cos(tilt / 2)])
    link = np.array([0.1, -0.3, 1.0])
    rot = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
    optical = (world - link - np.array([0.0, 0.0, 0.05])) @ rot  # into the tilted frame
    t = np.array([1_000_000, 2_000_000], np.int64)
    clouds = [PointCloud(int(ti), "optical", optical) for ti in t]
    q = np.tile([0, 0, 0, 1.0], (2, 1))
    t0 = np.array([0], np.int64)
    tfs = [
        TransformSeries("base_link", "left_tool", t, np.tile([0.0, 0, 0.5], (2, 1)), q),
        TransformSeries("base_link", "right_tool", t, np.tile([0.2, 0, 0.5], (2, 1)), q),
        TransformSeries("base_link", "camera_link", t0, [link], [[0, 0, 0, 1.0]]),
        TransformSeries("camera_link", "optical", t0, [[0.0, 0.0, 0.05]], [q_tilt]),
    ]
    sensor = {
        "jaw_width": 0.2,
        "jaw_axis": [0, 1, 0],
        "world_frame": "base_link",
        "gripper_a_frame": "left_tool",
        "gripper_b_frame": "right_tool",
    }
    meta = EpisodeMeta("t02", "real", "bandage", config={"sensor": sensor})
    return episodes.write(path, meta, clouds=clouds, transforms=tfs)


def test_extract_uses_the_episode_sensor_frames_and_composes_tf_chains(tmp_path: Path) -> None:
    src = _chained_cloud_episode(tmp_path / "in" / "t02.bandage.mcap")
    dst = tmp_path / "out" / src.name
    extract_episode(src, dst, ExtractParams())
    with episodes.open(dst) as ep:
        g = ep.graphs()
    assert g.frame_id == "base_link"
    assert np.abs(g.positions[..., 2] - 0.5).max() < 0.005
    grid = g.grid[0]
    assert abs(grid[0, 0, 0] - 0.0) < 0.01 and abs(grid[-1, 0, 0] - 0.2) < 0.01
    # Flags still win over the episode's configuration.
    with pytest.raises(InputError, match=r"no chain of transforms links world to left_tool"):
        extract_episode(src, tmp_path / "o.mcap", ExtractParams(world_frame="world"))


@pytest.mark.parametrize("make", [sim_episode, _flat_cloud_episode])
def test_outputs_keep_every_input_message(tmp_path: Path, make: Any) -> None:
    src = make(tmp_path / "in" / "x.bandage.mcap")
    dst = tmp_path / "out" / src.name
    extract_episode(src, dst, ExtractParams())
    assert validate(dst) == []
    with episodes.open(src) as a, episodes.open(dst) as b:
        assert set(a.topics) < set(b.topics)
        for topic, c in a.topics.items():
            if c.schema_name == PointCloud.SCHEMA:
                assert [m.data for m in b.raw_clouds(topic)] == [
                    m.data for m in a.raw_clouds(topic)
                ]
            else:
                assert b.messages([topic]) == a.messages([topic])
        assert b.content_hash() in hash_record_path(dst).read_text()
        counts = b.message_counts()
        clouds = {c.id for c in b.topics.values() if c.schema_name == PointCloud.SCHEMA}
        for ci in b._f.chunk_indexes:  # clouds and light channels still never share a chunk
            ids = set(ci.message_index_offsets)
            assert ids <= clouds or not ids & clouds
    stock = list(make_reader(io.BytesIO(dst.read_bytes())).iter_messages())
    assert len(stock) == sum(counts.values())


def test_replacing_a_topic_keeps_the_others(tmp_path: Path) -> None:
    src = sim_episode(tmp_path / "in" / "k.lift.mcap")
    g, s1, s2 = (tmp_path / d / src.name for d in ("g", "s1", "s2"))
    extract_episode(src, g, ExtractParams())
    smooth_episode(g, s1, SmoothParams())
    smooth_episode(s1, s2, SmoothParams(window=41))  # replaces the smoothed and paired topics
    assert validate(s2) == []
    with episodes.open(s1) as a, episodes.open(s2) as b:
        assert a.topics.keys() == b.topics.keys()
        assert np.array_equal(a.wrenches()["a"].force, b.wrenches()["a"].force)
        assert not np.array_equal(
            a.wrenches("/wrench_smoothed/")["a"].force, b.wrenches("/wrench_smoothed/")["a"].force
        )


def test_a_stage_names_a_damaged_episode_skips_it_and_does_the_rest(tmp_path: Path) -> None:
    # One byte of the metadata changed (a label 10 -> 30): the data-section CRC tells.
    good = sim_episode(tmp_path / "in" / "a.lift.mcap")
    bad = sim_episode(tmp_path / "in" / "b.lift.mcap", seed=1)
    data = bad.read_bytes()
    at = data.index(b'"elastic_stiffness":') + len(b'"elastic_stiffness":')
    bad.write_bytes(data[:at] + bytes([data[at] ^ 0x02]) + data[at + 1 :])
    report = run_stage(
        "extract-graphs", [good, bad], tmp_path / "out", ExtractParams(), executor="serial"
    )
    assert [p.name for p in report.written] == [good.name]
    assert [p for p, _ in report.failed] == [bad]
    why = report.failed[0][1]
    assert str(bad) in why and "data-section CRC" in why and "byte" in why
    assert not (tmp_path / "out" / bad.name).exists()


def test_run_stage_syncs_every_file_before_its_rename_and_the_folder_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import os

    for i in range(3):
        sim_episode(tmp_path / "in" / f"s{i}.lift.mcap", seed=i)
    events: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(src: Any, dst: Any) -> None:
        events.append(("replace", os.path.realpath(src)))
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    out = tmp_path / "out"
    run_stage("extract-graphs", [tmp_path / "in"], out, ExtractParams(), executor="serial")
    renamed = [path for kind, path in events if kind == "replace"]
    assert len(renamed) == 6  # three episodes, three hash records
    for path in renamed:
        synced = events.index(("fsync", path))
        assert synced < events.index(("replace", path)), f"{path} was renamed before its fsync"
    folder = [
        i for i, (kind, path) in enumerate(events) if kind == "fsync" and path == str(out.resolve())
    ]
    assert folder == [len(events) - 1], "the output folder is synced once, after every rename"


def test_a_failed_commit_is_reported_for_its_episode_and_leaves_no_partial_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import edopipe.preprocess.run

    for i in range(3):
        sim_episode(tmp_path / "in" / f"s{i}.lift.mcap", seed=i)
    real = edopipe.preprocess.run.write_bytes_atomic

    def write(final: Path, data: bytes, **kw: Any) -> None:
        if final.name.startswith("s1."):  # the driver's write of what the worker made
            raise OSError(28, "No space left on device")
        real(final, data, **kw)

    monkeypatch.setattr(edopipe.preprocess.run, "write_bytes_atomic", write)
    out = tmp_path / "out"
    report = run_stage("extract-graphs", [tmp_path / "in"], out, ExtractParams(), executor="serial")
    assert sorted(p.name for p in report.written) == ["s0.lift.mcap", "s2.lift.mcap"]
    [(src, why)] = report.failed
    assert src.name == "s1.lift.mcap"
    assert "s1.lift.mcap could not be put in place" in why and "No space left" in why
    assert sorted(p.name for p in out.iterdir()) == [
        "s0.lift.mcap",
        "s0.lift.mcap.sha256",
        "s2.lift.mcap",
        "s2.lift.mcap.sha256",
    ]


def test_pool_workers_write_and_the_run_commits_the_same_bytes_as_serial(tmp_path: Path) -> None:
    for i in range(3):
        sim_episode(tmp_path / "in" / f"s{i}.lift.mcap", seed=i)
    serial, pool = tmp_path / "serial", tmp_path / "pool"
    run_stage("extract-graphs", [tmp_path / "in"], serial, ExtractParams(), executor="serial")
    report = run_stage(
        "extract-graphs", [tmp_path / "in"], pool, ExtractParams(), executor="process", workers=2
    )
    assert len(report.written) == 3
    assert sorted(p.name for p in pool.iterdir()) == sorted(p.name for p in serial.iterdir())
    for p in serial.iterdir():
        assert (pool / p.name).read_bytes() == p.read_bytes(), p.name


def test_an_output_recorded_under_an_older_content_hash_is_redone(tmp_path: Path) -> None:
    import json

    src = sim_episode(tmp_path / "in" / "k.lift.mcap")
    dst = tmp_path / "out" / src.name
    assert extract_episode(src, dst, ExtractParams()) == "written"
    assert extract_episode(src, dst, ExtractParams()) == "skipped"
    record = hash_record_path(dst)
    old = json.loads(record.read_text())
    del old["definition"]
    record.write_text(json.dumps(old))
    assert episodes.read_hash_record(dst) is None
    assert extract_episode(src, dst, ExtractParams()) == "written"
    assert json.loads(record.read_text())["definition"] == episodes.CONTENT_HASH


def test_a_record_of_the_file_s_bytes_gives_the_content_hash_without_decoding(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Split and export take an episode's content hash from its record when the record's
    SHA-256 is of the file's bytes; a changed file, or a record without it, is decoded."""
    import json

    from edopipe.datasets import split

    src = sim_episode(tmp_path / "in" / "k.lift.mcap")
    dst = tmp_path / "out" / src.name
    extract_episode(src, dst, ExtractParams())
    with episodes.open(dst) as ep:
        truth = ep.content_hash()
    record = json.loads(hash_record_path(dst).read_text())
    assert record["file_sha256"] == episodes.file_sha256(dst)
    assert episodes.recorded_content_hash(dst) == truth
    decoded: list[str] = []
    real = episodes.Episode.content_hash
    monkeypatch.setattr(
        episodes.Episode, "content_hash", lambda ep: decoded.append(ep.path.name) or real(ep)
    )
    split([dst], tmp_path / "a.json", seed=0)
    assert decoded == [] and truth in (tmp_path / "a.json").read_text()
    # the same file changed after its record: decoded, and the new content is what counts
    data = bytearray(dst.read_bytes())
    dst.write_bytes(bytes(data) + b"\0")  # bytes after the end: the file no longer matches
    assert episodes.recorded_content_hash(dst) is None
    del record["file_sha256"]  # a record of an older edopipe: decoded too
    hash_record_path(dst).write_text(json.dumps(record))
    dst.write_bytes(bytes(data))
    assert episodes.recorded_content_hash(dst) is None
    split([dst], tmp_path / "b.json", seed=0)
    assert decoded == [dst.name]
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()


# -- the sensor model: camera graphs and force noise on simulated episodes ---------------------

TINY_SIM = replace(TINY, cloud_points=SimConfig().cloud_points)  # the simulate tests' 5 x 5 cloth
FAST_CAMERA = {"width": 424, "height": 240}  # the rig's camera, its depth decimated by 2


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Real simulated episodes (pybullet, a 5 x 5 mesh): lift and bandage of one cloth."""
    out = tmp_path_factory.mktemp("sim")
    grid = grid_from_values("tiny", (20.0,), (1.0,), TINY_SIM)
    report = simulate("lift,bandage", grid, out, workers=1, executor="serial", progress=False)
    report.raise_for_failures()
    return {o.environment.value: out / o.filename for o in report.outcomes}


def _camera(**over: Any) -> ExtractParams:
    kw: dict[str, Any] = {"graph_source": "camera", "sensor_model": "rig", "camera": FAST_CAMERA}
    return ExtractParams(**{**kw, **over})


@pytest.mark.parametrize("env", ["lift", "bandage"])
def test_camera_graphs_of_a_simulated_episode_carry_their_truth_and_error(
    simulated: dict[str, Path], tmp_path: Path, env: str
) -> None:
    src = simulated[env]
    report = run_stage("extract-graphs", [src], tmp_path / "out", _camera(), executor="serial")
    dst = tmp_path / "out" / src.name
    assert report.written == [dst] and not report.failed
    with episodes.open(src) as orig, episodes.open(dst) as ep:
        mesh = orig.graphs(TOPIC_MESH)
        g, truth = ep.graphs(), ep.graphs(TOPIC_GRAPH_MESH)
        notes = ep.meta.lineage[-1]["notes"]
        assert set(orig.topics) | {TOPIC_GRAPH, TOPIC_GRAPH_MESH} == set(ep.topics)
        assert ep.graphs(TOPIC_MESH).positions.tobytes() == mesh.positions.tobytes()  # kept
    assert (g.rows, g.cols, g.positions.shape) == (8, 8, (30, 64, 3))
    assert np.array_equal(g.t_ns, mesh.t_ns) and np.array_equal(truth.t_ns, mesh.t_ns)
    assert g.valid is not None and g.valid.mean() > 0.9
    # The truth is the mesh's surface at the graph's nodes: its corners are the mesh's corners.
    corners = mesh.positions[:, [0, 4, 20, 24]]
    np.testing.assert_allclose(truth.positions[:, [0, 7, 56, 63]], corners, atol=1e-6)
    err = np.linalg.norm(g.positions - truth.positions, axis=2)[g.valid] * 1e3
    e = notes["graph_error_mm"]
    assert notes["from"] == "simulated depth camera" and notes["camera"]["width"] == 424
    assert e["nodes"] == int(g.valid.sum()) and e["invalid_nodes"] == int((~g.valid).sum())
    assert e["mean"] == pytest.approx(float(err.mean()), abs=1e-3)
    assert e["max"] == pytest.approx(float(err.max()), abs=1e-3)
    assert 0.3 < e["mean"] < 15  # mm
    assert report.graph_errors == {src.name: e}
    (line,) = report.notes()
    assert "camera graphs against the mesh" in line and f"mean {e['mean']:.2f} mm" in line


def test_camera_graphs_are_seeded_and_the_mesh_stays_the_default(
    simulated: dict[str, Path], tmp_path: Path
) -> None:
    src = simulated["lift"]
    a, b, c, d = (tmp_path / k / src.name for k in "abcd")
    extract_episode(src, a, _camera())
    extract_episode(src, b, _camera())
    extract_episode(src, c, _camera(seed=1))
    assert a.read_bytes() == b.read_bytes()
    with episodes.open(a) as ea, episodes.open(c) as ec:
        assert ea.graphs().positions.tobytes() != ec.graphs().positions.tobytes()
        assert ea.graphs(TOPIC_GRAPH_MESH).positions.tobytes() == (
            ec.graphs(TOPIC_GRAPH_MESH).positions.tobytes()
        )
    assert extract_episode(src, a, _camera()) == "skipped"  # the params survive the lineage
    extract_episode(src, d, ExtractParams(rows=5, cols=5))  # a mesh graph: at most 5 x 5
    with episodes.open(d) as ep:
        assert TOPIC_GRAPH_MESH not in ep.topics
        assert ep.meta.lineage[-1]["notes"] == {"from": "simulation mesh"}
        assert ep.meta.lineage[-1]["params"]["graph_source"] == "mesh"


def test_an_exact_camera_graph_is_the_extraction_of_the_exact_surface(
    simulated: dict[str, Path], tmp_path: Path
) -> None:
    src = simulated["bandage"]
    exact, rig = tmp_path / "exact" / src.name, tmp_path / "rig" / src.name
    extract_episode(src, exact, _camera(sensor_model="none"))
    extract_episode(src, rig, _camera())
    with episodes.open(exact) as ex, episodes.open(rig) as ri:
        e0 = ex.meta.lineage[-1]["notes"]["graph_error_mm"]
        e1 = ri.meta.lineage[-1]["notes"]["graph_error_mm"]
        assert ex.meta.lineage[-1]["notes"]["camera"]["depth_noise_at_1m"] == 0
    # The sensor changes the extraction's own error by little: the error is the method's.
    assert e0["mean"] > 0.3 and abs(e1["mean"] - e0["mean"]) < 1.0


def test_real_episodes_take_their_graphs_from_their_clouds_whatever_the_source(
    tmp_path: Path,
) -> None:
    src = _flat_cloud_episode(tmp_path / "in" / "t01.bandage.mcap")
    a, b = tmp_path / "a" / src.name, tmp_path / "b" / src.name
    extract_episode(src, a, ExtractParams())
    extract_episode(src, b, _camera())
    with episodes.open(a) as ea, episodes.open(b) as eb:
        assert ea.graphs().positions.tobytes() == eb.graphs().positions.tobytes()
        assert TOPIC_GRAPH_MESH not in eb.topics


def test_force_noise_is_added_before_smoothing_and_seeded(
    simulated: dict[str, Path], tmp_path: Path
) -> None:
    g = tmp_path / "g" / simulated["lift"].name
    extract_episode(simulated["lift"], g, ExtractParams(rows=5, cols=5))
    exact, noisy, again, other = (tmp_path / k / g.name for k in ("exact", "n", "n2", "n3"))
    smooth_episode(g, exact, SmoothParams())
    smooth_episode(g, noisy, SmoothParams(sensor_model="rig"))
    smooth_episode(g, again, SmoothParams(sensor_model="rig"))
    smooth_episode(g, other, SmoothParams(sensor_model="rig", seed=5))
    assert noisy.read_bytes() == again.read_bytes()
    with episodes.open(exact) as ex, episodes.open(noisy) as no, episodes.open(other) as ot:
        raw = ex.wrenches()
        assert no.wrenches()["a"].force.tobytes() == raw["a"].force.tobytes()  # stays exact
        notes = no.meta.lineage[-1]["notes"]
        assert (
            notes["force_noise"]["noise_force_z"] == 0.15
            and "force_noise" not in (ex.meta.lineage[-1]["notes"])
        )
        for sensor in ("a", "b"):
            d = (
                no.wrenches(SMOOTHED_PREFIX)[sensor].force
                - ex.wrenches(SMOOTHED_PREFIX)[sensor].force
            )
            # Smoothing keeps the bias and thins the white noise.
            assert float(np.abs(d.mean(axis=0)).max()) > 0.01
            assert (d.std(axis=0) < 0.5 * np.array([0.035, 0.035, 0.15])).all()
            o = ot.wrenches(SMOOTHED_PREFIX)[sensor].force
            assert o.tobytes() != no.wrenches(SMOOTHED_PREFIX)[sensor].force.tobytes()
        np.testing.assert_array_equal(
            no.wrenches(PAIRED_PREFIX)["a"].t_ns, ex.wrenches(PAIRED_PREFIX)["a"].t_ns
        )


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: ExtractParams(graph_source="cam"), r"graph source 'cam' is not one of mesh, ca"),
        (lambda: ExtractParams(sensor_model="rigg"), r"sensor model 'rigg'.*Did you mean 'rig'"),
        (lambda: _camera(camera={"dropuot": 0.1}), r"'dropuot'.*Did you mean 'dropout'"),
        (lambda: _camera(camera={"dropout": -0.1}), r"camera\.dropout must be a non-negative"),
        (lambda: _camera(camera={"baseline": float("nan")}), r"camera\.baseline"),
        (lambda: _camera(seed=-1), r"seed must be a non-negative integer"),
        (lambda: SmoothParams(force_noise={"noise_force_z": -1}), r"force_noise\.noise_force_z"),
        (lambda: SmoothParams(force_noise={"bias": 1}), r"force_noise parameter 'bias'"),
        (lambda: SmoothParams(seed=1.5), r"seed must be a non-negative integer, not 1\.5"),
    ],
)
def test_a_bad_sensor_parameter_is_a_usage_error_naming_it(make: Any, message: str) -> None:
    with pytest.raises(UsageError, match=message) as info:
        make()
    assert info.value.exit_code == 2


def test_a_mesh_without_its_simulator_config_cannot_be_filmed(tmp_path: Path) -> None:
    src = sim_episode(tmp_path / "in" / "k.lift.mcap")  # a mesh, but no config.sim
    with pytest.raises(InputError, match=r"k\.lift\.mcap \(sample k10-b0\.5\) has no simulator"):
        extract_episode(src, tmp_path / "out" / src.name, _camera())
    report = run_stage("extract-graphs", [src], tmp_path / "o", _camera(), executor="serial")
    assert not report.written and "graph_source = mesh" in report.failed[0][1]
    assert report.notes() == []
