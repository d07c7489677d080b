"""The defensive MCAP reader: truncation, bit flips, decompression bombs, salvage."""

from __future__ import annotations

import io
import struct
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.writer import Writer

from edopipe import episodes
from edopipe.errors import CorruptFileError, EdopipeError
from edopipe.inspect import validate
from edopipe.io import mcapfile
from edopipe.io.mcapfile import MAGIC, Limits, McapFile, indexed_messages
from edopipe.io.mcapwriter import McapWriter
from tests.conftest import write_episode


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    return write_episode(tmp_path_factory.mktemp("ep") / "e.mcap", clouds=2, points=50).read_bytes()


def _try_everything(path: Path) -> None:
    """Open, read every accessor and validate; only EdopipeError may escape."""
    try:
        with episodes.open(path) as ep:
            ep.wrenches()
            ep.graphs()
            ep.actions()
            ep.transforms()
            list(ep.clouds())
            ep.content_hash()
    except EdopipeError:
        pass
    problems = validate(path)
    assert all(isinstance(str(p), str) for p in problems)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(cut=st.floats(0.0, 1.0))
def test_truncated_files_only_raise_edopipe_errors(good: bytes, tmp_path: Path, cut: float) -> None:
    p = tmp_path / "t.mcap"
    n = int(len(good) * cut)
    p.write_bytes(good[:n])
    _try_everything(p)
    if n < len(good):
        assert validate(p), "a truncated file must not validate"


@settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(pos=st.integers(0, 10**9), bit=st.integers(0, 7), indexed=st.booleans())
def test_bit_flips_only_raise_edopipe_errors_and_never_change_what_is_read(
    good: bytes, tmp_path: Path, pos: int, bit: int, indexed: bool
) -> None:
    data = bytearray(good)
    data[pos % len(data)] ^= 1 << bit
    p = tmp_path / "f.mcap"
    p.write_bytes(bytes(data))
    with pytest.MonkeyPatch.context() as mp:
        if indexed:  # every chunk through its message indexes, however few messages it holds
            mp.setattr(mcapfile, "INDEXED_MIN", 0)
        _try_everything(p)
        try:
            with episodes.open(p) as ep:
                got = {t: list(b) for t, b in ep.payloads(ep.topics).items()}
        except EdopipeError:
            return
    with episodes.open(_write(tmp_path / "ok.mcap", good)) as ep:
        want = {t: list(b) for t, b in ep.payloads(ep.topics).items()}
    if got.keys() == want.keys():  # a flip in a topic name reads as another topic
        assert got == want or validate(p), "a flip changed messages and nothing noticed"


def test_every_payload_bit_flip_is_detected(good: bytes, tmp_path: Path) -> None:
    """With chunk and data CRCs on, a flip anywhere in the data section is reported."""
    with McapFile(_write(tmp_path / "g.mcap", good)) as f:
        starts = sorted(ci.chunk_start_offset for ci in f.chunk_indexes)
    missed = []
    for pos in range(starts[0] + 40, len(good) // 2, max(1, len(good) // 400)):
        data = bytearray(good)
        data[pos] ^= 0x10
        p = _write(tmp_path / "f.mcap", bytes(data))
        if not validate(p):
            missed.append(pos)
    assert not missed, f"undetected flips at {missed[:5]}"


def _write(p: Path, data: bytes) -> Path:
    p.write_bytes(data)
    return p


def test_declared_chunk_size_is_bounded_before_allocation(good: bytes, tmp_path: Path) -> None:
    p = _write(tmp_path / "g.mcap", good)
    with McapFile(p) as f:
        start = f.chunk_indexes[0].chunk_start_offset
    data = bytearray(good)
    # Chunk body: start, end times (16 bytes), then the uncompressed size: claim 1 TB.
    struct.pack_into("<Q", data, start + 9 + 16, 10**12)
    p = _write(tmp_path / "bomb.mcap", bytes(data))
    with McapFile(p) as f, pytest.raises(CorruptFileError, match="over the limit"):
        list(f.read_chunk(f.chunk_indexes[0]))
    with (
        McapFile(p, Limits(max_chunk_bytes=1 << 20)) as f,
        pytest.raises(CorruptFileError, match="corrupt MCAP at byte"),
    ):
        list(f.walk())


def test_declared_record_length_is_bounded(tmp_path: Path) -> None:
    data = MAGIC + struct.pack("<BQ", 0x01, 2**63) + b"xx"
    p = _write(tmp_path / "r.mcap", data)
    with pytest.raises(
        CorruptFileError, match="declares 9223372036854775808 bytes but only 2 remain"
    ):
        McapFile(p)


def test_salvage_recovers_complete_messages(good: bytes, tmp_path: Path) -> None:
    p = _write(tmp_path / "g.mcap", good)
    with McapFile(p) as f:
        total = sum(1 for k, _ in f.walk() if k == "message")
        light_start = max(ci.chunk_start_offset for ci in f.chunk_indexes)
    cut = _write(tmp_path / "cut.mcap", good[: light_start + 2000])
    with McapFile(cut) as f:
        assert not f.has_summary
        with pytest.raises(CorruptFileError, match="ingest it with --salvage"):
            list(f.walk())
        losses: list = []
        got = [r for k, r in f.walk(salvage=True, losses=losses) if k == "message"]
    assert 2 <= len(got) < total
    assert losses and losses[0].lost_bytes > 0
    assert "lost" in losses[0].describe()


def test_salvage_reports_the_cut_offset_and_never_duplicates(good: bytes, tmp_path: Path) -> None:
    p = _write(tmp_path / "g.mcap", good)
    with McapFile(p) as f:
        full = [(r.channel_id, r.log_time) for k, r in f.walk() if k == "message"]
        light_start = max(ci.chunk_start_offset for ci in f.chunk_indexes)
    for cut_at in (light_start + 5, light_start + 3000, len(good) - 100):
        cut = _write(tmp_path / "cut.mcap", good[:cut_at])
        losses: list = []
        with McapFile(cut) as f:
            got = [
                (r.channel_id, r.log_time)
                for k, r in f.walk(salvage=True, losses=losses)
                if k == "message"
            ]
        assert len(got) == len(set(got)), "salvage yielded a message twice"
        assert set(got) <= set(full)
        if cut_at > len(good) - 200:  # only the summary is cut: every message survives
            assert sorted(got) == sorted(full) and not losses
            continue
        assert losses and light_start <= losses[0].offset <= cut_at


def _grouped(f: McapFile) -> dict[int, list[tuple[int, bytes]]]:
    """The reference: every message record by record, grouped by channel, in time order."""
    out: dict[int, list[tuple[int, bytes]]] = {cid: [] for cid in f.channels}
    for m in f.iter_messages():
        out[m.channel_id].append((m.log_time, m.data))
    return out


@settings(max_examples=40, deadline=None)
@given(
    msgs=st.lists(
        st.tuples(st.integers(0, 2), st.integers(0, 50), st.binary(max_size=40)), max_size=60
    ),
    chunk_size=st.sampled_from([1, 64, 1 << 20]),
)
def test_indexed_reads_equal_record_by_record_reads(
    msgs: list[tuple[int, int, bytes]], chunk_size: int
) -> None:
    # times out of order and repeated, empty payloads, chunks of one message or of all
    buf = io.BytesIO()
    w = McapWriter(buf, library="test", chunk_size=chunk_size)
    sid = w.register_schema("s", "", b"")
    for topic in ("/a", "/b", "/c"):
        w.register_channel(topic, "raw", sid)
    w.add_messages(msgs, group="light")
    w.finish()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "x.mcap"
        path.write_bytes(buf.getvalue())
        with McapFile(path) as f:
            want = _grouped(f)
            for ci in f.chunk_indexes:  # our writer's indexes are always usable
                index = f._message_index(ci)
                assert index is not None
                assert indexed_messages(f._chunk_data(ci), index) is not None
            got = f.read_payloads(set(f.channels), indexed_min=0)
            small = f.read_payloads(set(f.channels))  # record by record below the minimum
    assert {cid: list(p) for cid, p in got.items()} == want
    assert {cid: list(p) for cid, p in small.items()} == want


def _corrupt_index(good: bytes, tmp_path: Path, change: str) -> Path:
    """A copy of ``good`` whose light chunk's message index lies in one way."""
    with McapFile(_write(tmp_path / "g.mcap", good)) as f:
        ci = max(f.chunk_indexes, key=lambda c: len(c.message_index_offsets))
        _, off = sorted(ci.message_index_offsets.items())[0]
    data = bytearray(good)
    first = off + 9 + 6  # the first (log time, offset) entry
    if change == "time":
        data[first] ^= 1
    elif change == "offset":
        data[first + 8] ^= 4
    elif change == "channel":
        data[off + 9] ^= 0x40
    else:  # drop the last entry: the index no longer covers the chunk
        (size,) = struct.unpack_from("<I", data, off + 9 + 2)
        struct.pack_into("<I", data, off + 9 + 2, size - 16)
        struct.pack_into("<Q", data, off + 1, 6 + size - 16)
        data[first + size - 16 : first + size] = bytes([0x0F]) + bytes(15)  # no longer parsed
    return _write(tmp_path / f"{change}.mcap", bytes(data))


@pytest.mark.parametrize("change", ["time", "offset", "channel", "count"])
def test_a_lying_message_index_falls_back_to_the_records(
    good: bytes, tmp_path: Path, change: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(mcapfile, "INDEXED_MIN", 0)  # the fixture's chunks are small
    linear = []
    parse = mcapfile._linear_parts
    monkeypatch.setattr(mcapfile, "_linear_parts", lambda data: linear.append(1) or parse(data))
    with episodes.open(_write(tmp_path / "ok.mcap", good)) as ep:
        want = {t: list(p) for t, p in ep.payloads(ep.topics).items() if t != "/cloud"}
    assert not linear
    path = _corrupt_index(good, tmp_path, change)
    with episodes.open(path) as ep:
        got = {t: list(p) for t, p in ep.payloads(ep.topics).items() if t != "/cloud"}
    assert linear, "the damaged index was used"
    assert got == want


def test_chunks_of_the_stock_writer_are_read_record_by_record(tmp_path: Path) -> None:
    # The stock writer puts schema and channel records into chunks, so its message indexes
    # do not account for every byte of them.
    path = tmp_path / "stock.mcap"
    with path.open("wb") as fh:
        w = Writer(fh, chunk_size=200)
        w.start()
        sid = w.register_schema("s", "", b"")
        a, b = w.register_channel("/a", "raw", sid), w.register_channel("/b", "raw", sid)
        for i in range(50):
            w.add_message(a if i % 3 else b, 100 - i, bytes([i]) * (i % 7), 100 - i)
        w.finish()
    with McapFile(path) as f:
        ci = f.chunk_indexes[0]
        assert indexed_messages(f._chunk_data(ci), f._message_index(ci) or {}) is None
        want = _grouped(f)
        got = f.read_payloads(set(f.channels))
    assert {cid: list(p) for cid, p in got.items()} == want
    assert len(got[a]) + len(got[b]) == 50
