"""Tests of the simulate stage: grids, episodes on disk, determinism, resuming and failures."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from edopipe.core.records import ActionKind, Environment, Source
from edopipe.core.series import NodeOrder
from edopipe.errors import ConfigError, PartialFailure, UnsafeNameError, UsageError
from edopipe.io import episodes
from edopipe.io.episodes import (
    HASH_SUFFIX,
    TOPIC_CLOUD,
    TOPIC_MESH,
    TOPIC_MESH_EDGES,
    TOPIC_MESH_POINTS,
)
from edopipe.sim.grid import Grid, Sample, SimConfig, grid_from_values, load_grid
from edopipe.sim.run import (
    SimulateReport,
    Status,
    episode_paths,
    hash_record_path,
    parse_envs,
    simulate,
    verify_episode,
)

TINY = SimConfig(
    rows=5,
    cols=5,
    settle_steps=24,
    pull_steps=30,
    pull_observations=31,
    lift_move_steps=1,
    lift_settle_steps=2,
    bandage_move_steps=1,
    bandage_settle_steps=2,
    cloud_points=200,
)


def tiny_grid(ks: tuple[float, ...] = (20.0, 40.0), kbs: tuple[float, ...] = (1.0,)) -> Grid:
    return grid_from_values("tiny", ks, kbs, TINY)


def files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if not p.name.startswith(".")}


def run(out: Path, grid: Grid | None = None, envs: str = "pull", **kw: Any) -> SimulateReport:
    opts: dict[str, Any] = {"workers": 1, "executor": "serial", "seed": 7, "progress": False}
    opts.update(kw)
    return simulate(envs, grid or tiny_grid(), out, **opts)


# grids -----------------------------------------------------------------------------------


def test_paper_grid_has_143_samples() -> None:
    g = load_grid("paper")
    assert len(g) == 143
    assert g.stiffness_values == [10.0 + 3 * i for i in range(13)]
    assert g.bending_values == [round(0.01 + 0.5 * i, 2) for i in range(11)]
    assert g.samples[0].sample_id == "k10.0-b0.01" and g.samples[-1].sample_id == "k46.0-b5.01"
    assert (g.config.scale, g.config.rows, g.config.cols, g.config.rate_hz) == (5.0, 15, 15, 240)
    assert g.rows()[1] == {
        "sample_id": "k10.0-b0.51",
        "elastic_stiffness": 10.0,
        "bending_stiffness": 0.51,
    }


def test_quick_grid_spans_the_paper_corners_on_a_coarse_mesh() -> None:
    g = load_grid("quick")
    ids = [s.sample_id for s in g]
    assert len(ids) == 12
    assert {"k10.0-b0.01", "k10.0-b5.01", "k46.0-b0.01", "k46.0-b5.01"} <= set(ids)
    assert (g.config.rows, g.config.cols) == (9, 9)


def test_user_grid_file(tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text(
        'description = "two by three"\n[grid]\nelastic_stiffness = [12, 24.5]\n'
        "bending_stiffness = { start = 0.0, stop = 1.0, num = 3 }\n[sim]\nrows = 6\nmass = 0.2\n"
    )
    g = load_grid(path)
    assert g.name == "mine" and len(g) == 6 and g.config.rows == 6 and g.config.mass == 0.2
    assert [s.sample_id for s in g][:3] == ["k12.0-b0.0", "k12.0-b0.5", "k12.0-b1.0"]
    assert load_grid(path, rows=7).config.rows == 7


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[grid]\nelastic_stiffness = [1]\n", r"missing: bending_stiffness"),
        (
            "[grid]\nelastic_stiffness = [1]\nbending_stiffness = [1]\ncolor = 2\n",
            r"unknown: color",
        ),
        ("foo = 1\n[grid]\n", r"unknown top-level key\(s\) foo"),
        (
            "[grid]\nelastic_stiffness = {start = 5, stop = 1, step = 1}\nbending_stiffness = 1\n",
            r"needs start <= stop and a positive step",
        ),
        (
            "[grid]\nelastic_stiffness = 'soft'\nbending_stiffness = 1\n",
            r"must be a number, a list of numbers, or a table",
        ),
        (
            "[grid]\nelastic_stiffness = [1, 1]\nbending_stiffness = 1\n",
            r"two samples with id 'k1.0-b1.0'",
        ),
        (
            "[grid]\nelastic_stiffness = 1\nbending_stiffness = 1\n[sim]\nrowz = 3\n",
            r"unknown simulator parameter\(s\) rowz",
        ),
        (
            "[grid]\nelastic_stiffness = 1\nbending_stiffness = 1\n[sim]\npull_steps = 100\n",
            r"pull_steps \(100\) must be a multiple of pull_observations - 1 \(40\)",
        ),
        (
            "[grid]\nelastic_stiffness = 1\nbending_stiffness = 1\n[sim]\nscale = -5\n",
            r"scale must be positive, not -5.0",
        ),
        ("[grid\n", r"could not be read as TOML"),
    ],
)
def test_bad_grid_files_are_config_errors(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_grid(path)


def test_unknown_grid_name_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"'papr' is neither a built-in grid \(paper, quick\)"):
        load_grid("papr")


def test_sim_config_rejects_wrong_types() -> None:
    with pytest.raises(ConfigError, match=r"rows must be an integer, not 9.5"):
        SimConfig(rows=9.5)
    with pytest.raises(ConfigError, match=r"mass must be a number, not 'heavy'"):
        SimConfig(mass="heavy")
    with pytest.raises(ConfigError, match=r"elastic_stiffness of a sample must be finite and >= 0"):
        Sample(-1.0, 0.1)
    with pytest.raises(UnsafeNameError, match=r"sample id '../x' is not allowed"):
        Sample(1.0, 0.1, sample_id="../x")


# the stage -------------------------------------------------------------------------------


def test_dry_run_lists_the_grid_and_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "out"
    report = simulate("pull,lift", "paper", out, dry_run=True, progress=False)
    assert report.dry_run and len(report.planned) == 286 and not out.exists()
    assert report.planned[1].filename == "k10.0-b0.01.lift.mcap"
    assert report.planned[0].physical["elastic_stiffness"] == 10.0
    assert "143 samples x 2 environments = 286 episodes" in report.summary()


def test_episodes_hold_the_recording_and_metadata(tmp_path: Path) -> None:
    report = run(tmp_path, tiny_grid((20.0,)), envs="pull,lift,bandage", cloud=True)
    assert [o.status for o in report.outcomes] == [Status.WRITTEN] * 3
    for env, kind, n_obs in (
        ("pull", ActionKind.DISPLACEMENT, 31),
        ("lift", ActionKind.DISPLACEMENT, 30),
        ("bandage", ActionKind.FORCE, 30),
    ):
        path = tmp_path / f"k20.0-b1.0.{env}.mcap"
        assert hash_record_path(path).name == f"k20.0-b1.0.{env}.mcap{HASH_SUFFIX}"
        with episodes.open(path) as ep:
            m = ep.meta
            assert (m.sample_id, m.source, m.environment, m.seed) == (
                "k20.0-b1.0", Source.SIM, Environment(env), 7,
            )  # fmt: skip
            assert (
                m.physical["elastic_stiffness"] == 20.0 and m.physical["bending_stiffness"] == 1.0
            )
            assert SimConfig(**m.config["sim"]) == TINY
            g = ep.graphs(TOPIC_MESH)
            assert (len(g), g.rows, g.cols, g.node_order) == (
                n_obs,
                5,
                5,
                NodeOrder.MESH_VERTEX_ORDER,
            )
            w = ep.wrenches()
            assert sorted(w) == ["a", "b"] and w["a"].frame_id == "gripper_a"
            assert np.all(np.diff(w["a"].t_ns) > 0) and len(w["a"]) >= len(g)
            a = ep.actions()
            assert a is not None and a.kind is kind and len(a) == n_obs
            np.testing.assert_array_equal(a.t_ns, g.t_ns)
            frames = {(s.parent, s.child) for s in ep.transforms()}
            assert {("world", "gripper_a"), ("world", "gripper_b")} <= frames
            assert (("world", "sphere") in frames) == (env == "lift")
            tf_a = ep.transform("world", "gripper_a")
            np.testing.assert_allclose(
                tf_a.translation[0], g.positions[0, 2], atol=5e-3
            )  # mid edge
            clouds = list(ep.clouds(TOPIC_CLOUD))
            assert len(clouds) == n_obs and 0 < len(clouds[0]) <= 200
            assert ep.content_hash() in hash_record_path(path).read_text()
    assert episode_paths(report)[0] == tmp_path / "k20.0-b1.0.pull.mcap"


def test_episodes_carry_the_mesh_for_foxglove(tmp_path: Path) -> None:
    """The 3D panel's view of the cloth: the mesh vertices as a foxglove.PointCloud and its edges
    as a foxglove.SceneUpdate line list, in the world frame of the tf tree, at the mesh's times;
    decoded here through the schemas the file embeds (the stock protobuf decoder), not edopipe's."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from edopipe.core.frames import TransformTree
    from edopipe.sim.cloth import grid_mesh

    run(tmp_path, tiny_grid((20.0,)), envs="lift")  # no sensor clouds: the mesh is there anyway
    path = tmp_path / "k20.0-b1.0.lift.mcap"
    with episodes.open(path) as ep:
        mesh = ep.graphs(TOPIC_MESH)
        frames = TransformTree(ep.transforms()).frames
        schemas = {t: c.schema_name for t, c in ep.topics.items()}
    assert schemas[TOPIC_MESH_POINTS] == "foxglove.PointCloud"
    assert schemas[TOPIC_MESH_EDGES] == "foxglove.SceneUpdate"
    assert "world" in frames
    edges = grid_mesh(TINY.rows, TINY.cols, TINY.width, TINY.length).edges
    assert len(edges) == 4 * 4 * 3 + 4 + 4  # a 5 x 5 grid: rows, columns and one diagonal a cell
    points, lines = [], []
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _s, channel, m, msg in reader.iter_decoded_messages(
            topics=[TOPIC_MESH_POINTS, TOPIC_MESH_EDGES]
        ):
            (points if channel.topic == TOPIC_MESH_POINTS else lines).append((m.log_time, msg))
    np.testing.assert_array_equal([t for t, _ in points], mesh.t_ns)
    np.testing.assert_array_equal([t for t, _ in lines], mesh.t_ns)
    for i, (_t, cloud) in enumerate(points):
        assert cloud.frame_id == "world" and cloud.point_stride == 12
        assert [f.name for f in cloud.fields] == ["x", "y", "z"]
        xyz = np.frombuffer(cloud.data, "<f4").reshape(-1, 3)
        np.testing.assert_array_equal(xyz, mesh.positions[i])
    for i, (_t, update) in enumerate(lines):
        (entity,) = update.entities
        assert (entity.frame_id, entity.id) == ("world", "cloth")
        (line,) = entity.lines
        assert line.type == line.LINE_LIST and line.pose.orientation.w == 1.0
        xyz = np.array([(p.x, p.y, p.z) for p in line.points], np.float32)
        np.testing.assert_array_equal(xyz, mesh.positions[i])
        np.testing.assert_array_equal(np.reshape(line.indices, (-1, 2)), edges)


def test_the_foxglove_channels_have_the_published_field_layout() -> None:
    """Every foxglove.* schema edopipe embeds has the field layout of Foxglove's own package."""
    official = pytest.importorskip("foxglove_schemas_protobuf")
    import importlib

    from google.protobuf import descriptor_pb2

    from edopipe.io.descriptors import MESSAGE_TYPES

    def layout(descriptor: Any) -> descriptor_pb2.FileDescriptorProto:
        proto = descriptor_pb2.FileDescriptorProto()
        descriptor.file.CopyToProto(proto)
        proto.ClearField("options")
        for message in proto.message_type:
            for f in message.field:
                f.ClearField("json_name")
        return proto

    names = [n for n in MESSAGE_TYPES if n.startswith("foxglove.")]
    assert {"foxglove.PointCloud", "foxglove.SceneUpdate"} <= set(names)
    for name in names:
        short = name.removeprefix("foxglove.")
        theirs = importlib.import_module(f"{official.__name__}.{short}_pb2")
        assert layout(MESSAGE_TYPES[name].DESCRIPTOR) == layout(
            getattr(theirs, short).DESCRIPTOR
        ), name


def test_same_seed_gives_byte_identical_files(tmp_path: Path) -> None:
    run(tmp_path / "one", envs="pull,lift", cloud=True)
    run(tmp_path / "two", envs="pull,lift", cloud=True)
    one, two = files(tmp_path / "one"), files(tmp_path / "two")
    assert len(one) == 8 and one == two
    run(tmp_path / "three", tiny_grid((20.0,)), envs="pull", cloud=True, seed=8)
    three = files(tmp_path / "three")
    assert three["k20.0-b1.0.pull.mcap"] != one["k20.0-b1.0.pull.mcap"]  # the seed matters


def test_output_does_not_depend_on_the_worker_count(tmp_path: Path) -> None:
    grid = tiny_grid((20.0, 30.0, 40.0))
    run(tmp_path / "w1", grid, executor="process", workers=1)
    run(tmp_path / "w2", grid, executor="process", workers=2)
    run(tmp_path / "serial", grid, executor="serial")
    w1 = files(tmp_path / "w1")
    assert len(w1) == 6 and w1 == files(tmp_path / "w2") == files(tmp_path / "serial")


@pytest.mark.slow
def test_ray_gives_the_same_files_as_the_process_pool(tmp_path: Path, ray_session: None) -> None:
    run(tmp_path / "ray", executor="ray", workers=2)
    run(tmp_path / "pool", executor="process", workers=2)
    assert files(tmp_path / "ray") == files(tmp_path / "pool")


def test_resume_skips_complete_episodes_and_redoes_broken_ones(tmp_path: Path) -> None:
    grid = tiny_grid((20.0, 30.0, 40.0))
    run(tmp_path, grid)
    before = files(tmp_path)
    again = run(tmp_path, grid)
    assert [o.status for o in again.outcomes] == [Status.SKIPPED] * 3
    # damage one episode, drop another's record, and leave a killed run's temporary file
    bad = tmp_path / "k20.0-b1.0.pull.mcap"
    data = bytearray(bad.read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad.write_bytes(bytes(data))
    hash_record_path(tmp_path / "k30.0-b1.0.pull.mcap").unlink()
    partial = tmp_path / ".k40.0-b1.0.pull.mcap.partial-999999999"
    partial.write_bytes(b"half")
    partial_record = tmp_path / ".k40.0-b1.0.pull.mcap.sha256.partial-999999999"
    partial_record.write_bytes(b"{")
    assert verify_episode(bad, episodes.open(tmp_path / "k40.0-b1.0.pull.mcap").meta) is not None
    report = run(tmp_path, grid)
    by = {o.sample_id: o for o in report.outcomes}
    assert by["k20.0-b1.0"].status is Status.WRITTEN and "replaced" in by["k20.0-b1.0"].reason
    assert by["k30.0-b1.0"].status is Status.WRITTEN
    assert "no k30.0-b1.0.pull.mcap.sha256 record" in by["k30.0-b1.0"].reason
    assert by["k40.0-b1.0"].status is Status.SKIPPED
    assert not partial.exists() and not partial_record.exists()
    assert files(tmp_path) == before  # redone byte for byte
    # other parameters (here: the seed of the clouds) make an episode stale
    stale = run(tmp_path, grid, seed=8)
    assert {o.reason for o in stale.outcomes} == {
        "replaced: written with other parameters, seed or simulator"
    }


def test_overwrite_redoes_everything(tmp_path: Path) -> None:
    grid = tiny_grid((20.0,))
    run(tmp_path, grid)
    report = run(tmp_path, grid, overwrite=True)
    assert [o.reason for o in report.outcomes] == ["replaced: overwrite requested"]


def test_a_failing_sample_is_reported_and_the_others_written(tmp_path: Path) -> None:
    grid = grid_from_values(
        "mixed", (20.0, 10000.0, 40.0), (0.01,), dataclasses.replace(TINY, settle_steps=60)
    )
    report = run(tmp_path, grid, executor="process", workers=2)
    assert [o.status for o in report.outcomes] == [Status.WRITTEN, Status.FAILED, Status.WRITTEN]
    failed = report.failed[0]
    assert (
        failed.filename == "k10000.0-b0.01.pull.mcap"
        and failed.physical["elastic_stiffness"] == 10000.0
    )
    assert "(elastic_stiffness=10000.0, bending_stiffness=0.01) exploded" in failed.reason
    assert not (tmp_path / failed.filename).exists()
    assert "2 episodes written, 0 skipped (complete and verified), 1 failed" in report.summary()
    with pytest.raises(PartialFailure, match=r"1 of 3 episodes failed; the others were written"):
        report.raise_for_failures()


def test_bad_arguments_are_usage_errors(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match=r"Unknown environment 'swing'; use one or more of"):
        parse_envs("pull,swing")
    assert parse_envs(["lift", Environment.PULL, "lift"]) == (Environment.LIFT, Environment.PULL)
    with pytest.raises(UsageError, match=r"No environment given"):
        parse_envs("")
    with pytest.raises(UsageError, match=r"The seed must be a non-negative integer, not -1"):
        run(tmp_path, seed=-1)
    (tmp_path / "file").write_text("x")
    with pytest.raises(UsageError, match=r"exists and is not a folder"):
        run(tmp_path / "file")
    with pytest.raises(UsageError, match=r"Unknown executor 'gpu'"):
        run(tmp_path / "x", executor="gpu")


def test_a_record_of_an_older_content_hash_is_named_as_such_and_redone(tmp_path: Path) -> None:
    import json

    grid = tiny_grid((20.0,))
    run(tmp_path, grid)
    path = tmp_path / "k20.0-b1.0.pull.mcap"
    record = hash_record_path(path)
    old = json.loads(record.read_text())
    del old["definition"]  # as edopipe wrote records before the hash had a named definition
    record.write_text(json.dumps(old))
    why = verify_episode(path, episodes.open(path).meta)
    assert why is not None and "made by an older edopipe" in why
    assert "edopipe-episode-content-v2" in why
    report = run(tmp_path, grid)
    assert [o.status for o in report.outcomes] == [Status.WRITTEN]
    assert "older edopipe" in report.outcomes[0].reason
