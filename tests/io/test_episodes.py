"""The episode store: round trips, byte determinism, chunk layout, content hash, atomicity."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from mcap.reader import make_reader

from edopipe.core.records import METADATA_NAME, EpisodeMeta
from edopipe.core.series import GraphSeries, PointCloud, WrenchSeries
from edopipe.errors import (
    CorruptFileError,
    InputError,
    OutputExistsError,
    SchemaVersionError,
    UnsafeNameError,
)
from edopipe.io import episodes
from tests.conftest import make_meta, write_episode


def test_round_trip(episode: Path) -> None:
    with episodes.open(episode) as ep:
        assert ep.meta == make_meta()
        w = ep.wrenches()
        assert sorted(w) == ["a", "b"] and len(w["a"]) == 200
        assert w["a"].force.dtype == np.float64 and w["a"].force.shape == (200, 3)
        g = ep.graphs()
        assert g.positions.shape == (10, 64, 3) and g.grid.shape == (10, 8, 8, 3)
        a = ep.actions()
        assert a is not None and a.unit == "N" and a.levels == 30
        np.testing.assert_allclose(a.value, np.linspace(0, 5, 10))
        tfs = ep.transforms()
        assert [s.child for s in tfs] == ["gripper_a", "gripper_b"]
        clouds = list(ep.clouds())
        assert len(clouds) == 4 and clouds[0].points.shape == (500, 3)
        assert set(clouds[0].fields) == {"intensity"}
        assert [c.t_ns for c in clouds] == sorted(c.t_ns for c in clouds)


def test_same_episode_twice_is_byte_identical(tmp_path: Path) -> None:
    a = write_episode(tmp_path / "a.mcap")
    b = write_episode(tmp_path / "b.mcap")
    assert a.read_bytes() == b.read_bytes()
    assert b"edopipe" in a.read_bytes()[:100]


def test_content_hash_ignores_framing_but_not_content(tmp_path: Path) -> None:
    a = write_episode(tmp_path / "a.mcap")
    b = tmp_path / "b.mcap"
    with episodes.open(a) as ep:
        h = ep.content_hash()
        clouds = list(ep.clouds())
        meta, w = ep.meta, ep.wrenches()
        g, act, tf = ep.graphs(), ep.actions(), ep.transforms()
    episodes.write(
        b,
        meta,
        clouds=clouds,
        wrenches=list(w.values()),
        graphs={"/graph": g},
        actions=act,
        transforms=tf,
        compression="zstd",
    )
    assert a.read_bytes() != b.read_bytes()
    with episodes.open(b) as ep:
        assert ep.content_hash() == h
    c = write_episode(tmp_path / "c.mcap", seed=1)
    with episodes.open(c) as ep:
        assert ep.content_hash() != h


def test_clouds_live_in_their_own_chunks(episode: Path) -> None:
    with episode.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    cloud_ids = {cid for cid, c in summary.channels.items() if c.topic == "/cloud"}
    for ci in summary.chunk_indexes:
        ids = set(ci.message_index_offsets)
        assert ids <= cloud_ids or not ids & cloud_ids, "a chunk mixes clouds and light channels"


def test_light_channels_do_not_read_cloud_chunks(
    episode: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    read = []
    with episodes.open(episode) as ep:
        orig = ep._f._read_chunk
        monkeypatch.setattr(ep._f, "_read_chunk", lambda info: read.append(info) or orig(info))
        ep.wrenches()
        ep.graphs()
        cloud_id = ep.topics["/cloud"].id
        assert read and all(cloud_id not in info.index for info in read)
        read.clear()
        assert len(list(ep.clouds())) == 4
    assert read and all(set(info.index) == {cloud_id} for info in read)


def test_stock_reader_decodes_without_our_code(episode: Path) -> None:
    from mcap_protobuf.decoder import DecoderFactory

    with episode.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        topics = {ch.topic: msg for _, ch, _, msg in reader.iter_decoded_messages()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert topics["/cloud"].point_stride == 16
    assert topics["/wrench/a"].sensor_id == "a"
    assert meta[METADATA_NAME]["sample_id"] == "s001"


def test_crcs_are_written_and_metadata_comes_first(episode: Path) -> None:
    from mcap.records import Chunk, DataEnd, Header, Metadata
    from mcap.stream_reader import StreamReader

    with episode.open("rb") as f:
        recs = list(StreamReader(f, emit_chunks=True, validate_crcs=True).records)
    assert isinstance(recs[0], Header) and isinstance(recs[1], Metadata)
    assert recs[1].name == METADATA_NAME
    assert all(r.uncompressed_crc for r in recs if isinstance(r, Chunk))
    assert [r.data_section_crc for r in recs if isinstance(r, DataEnd)] != [0]
    assert recs[-1].summary_crc != 0


def test_refuses_to_overwrite(episode: Path) -> None:
    with pytest.raises(OutputExistsError, match="already exists; remove it or pass --overwrite"):
        write_episode(episode)


def test_failed_write_leaves_nothing(tmp_path: Path) -> None:
    target = tmp_path / "x.mcap"
    with pytest.raises(InputError, match="timestamps must be strictly increasing"):
        with episodes.EpisodeWriter(target, make_meta()) as w:
            t = np.array([2, 1], np.int64)
            w.add_wrench(WrenchSeries("a", "f", t, np.zeros((2, 3)), np.zeros((2, 3))))
    assert list(tmp_path.iterdir()) == []


def test_cloud_times_must_increase(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="is not after the previous one"):
        with episodes.EpisodeWriter(tmp_path / "x.mcap", make_meta()) as w:
            w.add_cloud(PointCloud(5, "c", np.zeros((3, 3))))
            w.add_cloud(PointCloud(5, "c", np.zeros((3, 3))))


@pytest.mark.parametrize("bad", ["../x", "a/b", "..", "", "a b", "/abs"])
def test_unsafe_sample_ids_are_rejected(bad: str) -> None:
    with pytest.raises(UnsafeNameError, match="is not allowed"):
        make_meta(sample_id=bad)


def test_unsafe_sensor_id_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(UnsafeNameError, match="sensor id '../../etc' is not allowed"):
        with episodes.EpisodeWriter(tmp_path / "x.mcap", make_meta()) as w:
            w.add_wrench(WrenchSeries("../../etc", "f", [1], np.zeros((1, 3)), np.zeros((1, 3))))


def test_newer_major_schema_is_refused(tmp_path: Path) -> None:
    meta = EpisodeMeta("s1", "sim", "pull", schema_version="2.0")  # type: ignore[arg-type]
    p = episodes.write(tmp_path / "x.mcap", meta)
    with pytest.raises(SchemaVersionError, match=r"schema version 2.0, newer than"):
        episodes.open(p)


def test_missing_topic_names_what_exists(episode: Path) -> None:
    with (
        episodes.open(episode) as ep,
        pytest.raises(InputError, match="has no topic /graph/mesh; it has"),
    ):
        ep.graphs("/graph/mesh")


def test_not_an_episode(tmp_path: Path) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello world, not mcap")
    with pytest.raises(CorruptFileError, match="not an MCAP file"):
        episodes.open(p)


def test_graph_validity_mask_and_explicit_edges(tmp_path: Path) -> None:
    valid = np.ones((2, 4), bool)
    valid[1, 2] = False
    g = GraphSeries([1, 2], np.zeros((2, 4, 3)), 1, 4, valid=valid, edges=[[0, 1], [1, 2]])
    p = episodes.write(tmp_path / "g.mcap", make_meta(), graphs={"/graph": g})
    with episodes.open(p) as ep:
        back = ep.graphs()
    assert back.valid is not None and not back.valid[1, 2] and back.valid.sum() == 7
    assert back.edges is not None and back.edges.tolist() == [[0, 1], [1, 2]]


def test_writer_knows_the_content_hash(tmp_path: Path) -> None:
    p = tmp_path / "w.mcap"
    with episodes.EpisodeWriter(p, make_meta(), compute_hash=True) as w:
        w.add_cloud(PointCloud(5, "c", np.ones((3, 3))))
        w.add_wrench(WrenchSeries("a", "f", [1, 2], np.zeros((2, 3)), np.ones((2, 3))))
    with episodes.open(p) as ep:
        assert w.content_hash == ep.content_hash()


@pytest.mark.parametrize("first", ["/wrench/a", "/wrench/b", "/graph", "/tf"])
def test_reading_one_topic_reads_it_whole(tmp_path: Path, first: str) -> None:
    # Small chunks: every light topic spans several chunks of its own.
    p = tmp_path / "small-chunks.mcap"
    with episodes.open(write_episode(tmp_path / "src.mcap")) as src:
        w, g, act, tf = src.wrenches(), src.graphs(), src.actions(), src.transforms()
    with episodes.EpisodeWriter(p, make_meta(), chunk_size=4096) as wr:
        for s in w.values():
            wr.add_wrench(s)
        wr.add_graphs(g, "/graph")
        assert act is not None
        wr.add_actions(act)
        wr.add_transforms(tf)
    with episodes.open(p) as fresh:
        want = fresh.content_hash()
    with episodes.open(p) as ep:
        chunks = [set(ci.message_index_offsets) for ci in ep._f.chunk_indexes]
        assert len(chunks) > 5 and all(len(c) == 1 for c in chunks)
        ep.messages([first])
        counts = ep.message_counts()
        assert {t: len(m) for t, m in ep.messages(list(counts)).items()} == counts
        got = ep.wrenches()
        assert ep.content_hash() == want
    for s in ("a", "b"):
        np.testing.assert_array_equal(got[s].force, w[s].force)


@given(msgs=st.lists(st.tuples(st.integers(-(2**62), 2**62), st.binary(max_size=50)), max_size=20))
def test_topic_digest_is_the_same_from_pairs_and_streaming(
    msgs: list[tuple[int, bytes]],
) -> None:
    from edopipe.io.episodes import TopicHasher, topic_digest

    hasher = TopicHasher("/wrench/a", "edopipe.Wrench")
    for t, data in msgs:
        hasher.add(t, data)
    want = hasher.digest()
    assert topic_digest("/wrench/a", "edopipe.Wrench", list(msgs)) == want
    assert topic_digest("/wrench/a", "edopipe.Wrench", iter(msgs)) == want
    # moving a byte from one payload to the next changes the digest
    if len(msgs) >= 2 and msgs[0][1]:
        (t0, a), (t1, b) = msgs[0], msgs[1]
        moved = [(t0, a[:-1]), (t1, a[-1:] + b), *msgs[2:]]
        assert topic_digest("/wrench/a", "edopipe.Wrench", iter(moved)) != want
    assert topic_digest("/wrench/b", "edopipe.Wrench", iter(msgs)) != want
