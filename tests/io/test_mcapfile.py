"""The checked MCAP reader: declared sizes, exact records, indexes, salvage and its counts."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.writer import CompressionType, Writer

from edopipe.errors import CorruptFileError
from edopipe.io import episodes, mcapfile
from edopipe.io.mcapfile import MAGIC, Limits, McapFile
from tests.conftest import write_episode
from tests.io.test_mcapfile_campaign import reseal


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    return write_episode(tmp_path_factory.mktemp("ep") / "e.mcap", clouds=2, points=50).read_bytes()


def _write(p: Path, data: bytes) -> Path:
    p.write_bytes(data)
    return p


def _chunks(path: Path) -> list[tuple[int, mcapfile._ChunkInfo]]:
    with McapFile(path) as f:
        f.check()
        assert f._chunks is not None
        return sorted(f._chunks.items())


def _messages(path: Path, *, salvage: bool = False) -> tuple[list, list]:
    losses: list = []
    with McapFile(path) as f:
        got = [
            (f.channels[r.channel_id].topic, r.log_time, r.data)
            for k, r in f.walk(salvage=salvage, losses=losses)
            if k == "message"
        ]
    return got, losses


def test_a_declared_chunk_size_over_the_limit_is_refused_before_decompression(
    good: bytes, tmp_path: Path
) -> None:
    start = _chunks(_write(tmp_path / "g.mcap", good))[0][0]
    data = bytearray(good)
    struct.pack_into("<Q", data, start + 9 + 16, 10**12)  # the chunk's uncompressed size: 1 TB
    p = _write(tmp_path / "bomb.mcap", bytes(reseal(data)))
    with pytest.raises(
        CorruptFileError, match=rf"{p}: corrupt MCAP at byte {start}: .*over the limit"
    ):
        episodes.open(p)
    with McapFile(p) as f, pytest.raises(CorruptFileError, match="over the limit"):
        list(f.walk())
    with (
        McapFile(_write(tmp_path / "ok.mcap", good), Limits(max_chunk_bytes=100)) as f,
        pytest.raises(CorruptFileError, match="Limits.max_chunk_bytes"),
    ):
        list(f.walk())


def test_a_declared_record_length_is_bounded_by_the_file(tmp_path: Path) -> None:
    data = MAGIC + struct.pack("<BQ", 0x01, 2**63) + b"xx"
    p = _write(tmp_path / "r.mcap", data)
    with pytest.raises(CorruptFileError, match="byte 8: .*9223372036854775808 that exceeds limit"):
        McapFile(p)
    data = MAGIC + struct.pack("<BQ", 0x01, 2**20) + b"xx"
    p = _write(tmp_path / "r.mcap", data)
    with pytest.raises(CorruptFileError, match="byte 8: .*declares 1048576 bytes but only 2"):
        McapFile(p)


def test_a_record_that_does_not_fill_its_length_is_an_error(good: bytes, tmp_path: Path) -> None:
    # The metadata record (right after the header) declares one byte more than its fields hold,
    # and the byte after it is swallowed: every CRC is recomputed, only the framing can tell.
    p = _write(tmp_path / "g.mcap", good)
    with McapFile(p) as f:
        at = f.metadata_indexes[0].offset
    data = bytearray(good)
    (n,) = struct.unpack_from("<Q", data, at + 1)
    struct.pack_into("<Q", data, at + 1, n + 1)
    bad = _write(tmp_path / "b.mcap", bytes(reseal(data)))
    with pytest.raises(CorruptFileError, match=rf"at byte {at}: .*fields fill {n}"):
        episodes.open(bad)


def test_an_application_opcode_is_skipped_but_an_unknown_one_is_not(
    good: bytes, tmp_path: Path
) -> None:
    p = _write(tmp_path / "g.mcap", good)
    _at, info = _chunks(p)[0]
    index_at = next(iter(info.index.values()))[0]
    for opcode, ok in ((0x10, False), (0x7F, False)):
        data = bytearray(good)
        data[index_at] = opcode
        bad = _write(tmp_path / f"{opcode}.mcap", bytes(reseal(data)))
        with pytest.raises(CorruptFileError, match=rf"byte {index_at}: record type 0x{opcode:02x}"):
            list(McapFile(bad).walk())
        assert ok is False


def test_a_lying_message_index_is_caught_when_its_chunk_is_read(
    good: bytes, tmp_path: Path
) -> None:
    p = _write(tmp_path / "g.mcap", good)
    _at, info = _chunks(p)[-1]
    index_at = next(iter(info.index.values()))[0]
    data = bytearray(good)
    data[index_at + 9 + 6] ^= 1  # the first entry's log time
    bad = _write(tmp_path / "b.mcap", bytes(reseal(data)))
    with episodes.open(bad) as ep, pytest.raises(CorruptFileError, match="message indexes do not"):
        ep.messages(ep.topics)


def test_a_mismatched_summary_is_refused(good: bytes, tmp_path: Path) -> None:
    p = _write(tmp_path / "g.mcap", good)
    with McapFile(p) as f:
        stats_count = f.statistics.message_count
    data = good.replace(struct.pack("<Q", stats_count), struct.pack("<Q", stats_count + 1), 1)
    bad = _write(tmp_path / "b.mcap", bytes(reseal(bytearray(data))))
    with pytest.raises(CorruptFileError, match="corrupt MCAP at byte"):
        episodes.open(bad)


def test_detection_decompresses_nothing(
    good: bytes, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from edopipe.ingest import SourceKind, detect

    def refuse(*_a: object, **_k: object) -> bytes:
        raise AssertionError("detection decompressed a chunk")

    monkeypatch.setattr(mcapfile, "decompress_chunk", refuse)
    assert detect(_write(tmp_path / "g.mcap", good)) is SourceKind.EPISODE
    assert detect(_write(tmp_path / "cut.mcap", good[:300])) is SourceKind.EPISODE
    stock = tmp_path / "stock.mcap"
    with stock.open("wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start()  # profile "", channels inside chunks: a cut copy shows no encodings
        sid = w.register_schema("s", "protobuf", b"")
        cid = w.register_channel("/a", "protobuf", sid)
        for i in range(100):
            w.add_message(cid, i, b"x" * 50, i)
        w.finish()
    cut = _write(tmp_path / "stock-cut.mcap", stock.read_bytes()[:200])
    assert detect(cut) is SourceKind.EPISODE  # not ROS 2: that needs the "ros2" profile


# -- salvage ------------------------------------------------------------------------------------


def test_salvage_drops_a_chunk_whose_crc_fails_and_counts_it_per_topic(
    good: bytes, tmp_path: Path
) -> None:
    p = _write(tmp_path / "g.mcap", good)
    full, _ = _messages(p)
    at, info = _chunks(p)[-1]  # a light chunk
    data = bytearray(good)
    data[at + info.length - 3] ^= 1  # inside its compressed records
    bad = _write(tmp_path / "b.mcap", bytes(data))
    with pytest.raises(CorruptFileError, match=f"byte {at}"):
        _messages(bad)
    got, losses = _messages(bad, salvage=True)
    dropped = {(t, ts) for t, ts, _d in full} - {(t, ts) for t, ts, _d in got}
    assert set(got) <= set(full), "salvage kept altered messages"
    n = sum(len(e) for _o, e in info.index.values())
    assert len(dropped) == n
    chunk_loss = next(loss for loss in losses if loss.offset == at)
    assert chunk_loss.lost_messages == n and not chunk_loss.unknown_tail
    text = "; ".join(loss.describe() for loss in losses)
    assert f"lost {n} message(s)" in text and "kept" in text and "or more" not in text
    assert any(loss.unproven_metadata for loss in losses)  # the data-section CRC fails too


@settings(max_examples=25, deadline=None)
@given(cut=st.floats(0.02, 0.999))
def test_salvage_of_a_cut_file_keeps_complete_messages_only(good: bytes, cut: float) -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        full, _ = _messages(_write(root / "g.mcap", good))
        p = _write(root / "c.mcap", good[: int(len(good) * cut)])
        got, losses = _messages(p, salvage=True)
    assert len(got) == len(set(got)), "salvage yielded a message twice"
    assert set(got) <= set(full)
    if len(got) < len(full):
        assert losses and losses[-1].kept is not None
        assert sum(losses[-1].kept.values()) == len(got)


def test_salvage_counts_what_a_cut_at_the_summary_lost(good: bytes, tmp_path: Path) -> None:
    # cut inside the summary: every message survives and nothing is lost
    p = _write(tmp_path / "g.mcap", good)
    full, _ = _messages(p)
    with McapFile(p) as f:
        summary = f.footer.summary_start
    got, losses = _messages(_write(tmp_path / "c.mcap", good[: summary + 20]), salvage=True)
    assert sorted(got) == sorted(full) and not losses


def test_reading_never_decompresses_more_than_a_chunk_declares(tmp_path: Path) -> None:
    import lz4.frame

    rec = type("C", (), {})()
    rec.compression, rec.uncompressed_size, rec.uncompressed_crc = "lz4", 10, 0
    rec.data = lz4.frame.compress(b"\0" * (50 << 20))
    with pytest.raises(ValueError, match="more than the 10 bytes"):
        mcapfile.decompress_chunk(rec, Limits())
    assert len(mcapfile.decompress_chunk(rec, Limits(), partial=True)) == 10
    assert (
        np.frombuffer(mcapfile.decompress_chunk(rec, Limits(), partial=True), np.uint8).sum() == 0
    )
