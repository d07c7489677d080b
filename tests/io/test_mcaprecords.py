"""The two records parsed without the stock reader, checked against it: chunk messages and
message-index entries. Ours must give what the stock reader gives on any well-formed records,
and be at least as strict on damaged ones."""

from __future__ import annotations

import io
import struct
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap import records as mr
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.stream_reader import breakup_chunk

from edopipe.io.mcaprecords import (
    DEFAULT_LIMITS,
    Bad,
    RawMessage,
    _message_index,
    chunk_records,
)

u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFF_FFFF)
u64 = st.integers(0, 0xFFFF_FFFF_FFFF_FFFF)
message = st.builds(
    mr.Message,
    channel_id=u16,
    log_time=u64,
    data=st.binary(max_size=300),
    publish_time=u64,
    sequence=u32,
)
schema = st.builds(
    mr.Schema,
    id=st.integers(1, 0xFFFF),
    name=st.text(max_size=20),
    encoding=st.sampled_from(["protobuf", "jsonschema"]),
    data=st.binary(max_size=50),
)
channel = st.builds(
    mr.Channel,
    id=u16,
    topic=st.text(max_size=20),
    message_encoding=st.just("protobuf"),
    metadata=st.dictionaries(st.text(max_size=5), st.text(max_size=5), max_size=2),
    schema_id=u16,
)


def _chunk(recs: list[Any]) -> bytes:
    builder = RecordBuilder()
    for rec in recs:
        rec.write(builder)
    return bytes(builder.end())


def _stock(data: bytes) -> list[Any]:
    """The chunk's records as the stock reader reads them (``breakup_chunk``)."""
    return breakup_chunk(mr.Chunk("", data, 0, 0, 0, len(data)))


def _ours(data: bytes) -> tuple[list[Any], int]:
    """The records ``chunk_records`` reads, then "error" if it raised; where the last ended."""
    out: list[Any] = []
    last = 0
    try:
        for _off, end, rec in chunk_records(data, DEFAULT_LIMITS):
            last = end
            if isinstance(rec, RawMessage):
                rec = mr.Message(
                    channel_id=rec.channel_id,
                    log_time=rec.log_time,
                    data=rec.data,
                    publish_time=rec.publish_time,
                    sequence=rec.sequence,
                )
            out.append(rec)
    except Bad:
        out.append("error")
    return out, last


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(message, message, message, schema, channel), max_size=30))
def test_chunk_records_are_what_the_stock_reader_reads(recs: list[Any]) -> None:
    data = _chunk(recs)
    assert _ours(data) == (recs, len(data))
    assert _stock(data) == recs


@settings(max_examples=100, deadline=None)
@given(st.lists(message, min_size=1, max_size=10), st.data())
def test_a_chunk_cut_inside_a_record_gives_the_messages_before_it_then_an_error(
    recs: list[Any], data: st.DataObject
) -> None:
    whole = _chunk(recs)
    ends = [len(_chunk(recs[: i + 1])) for i in range(len(recs))]
    cut = data.draw(st.integers(1, len(whole) - 1).filter(lambda c: c not in ends))
    ours, _last = _ours(whole[:cut])
    assert ours == [*recs[: sum(e <= cut for e in ends)], "error"]
    with pytest.raises(Bad, match="the bytes end inside a record|remain") as err:
        list(chunk_records(whole[:cut], DEFAULT_LIMITS))
    assert err.value.cut


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(message, message, channel), min_size=1, max_size=8), st.data())
def test_a_damaged_chunk_reads_as_the_stock_reader_reads_it_or_fails(
    recs: list[Any], data: st.DataObject
) -> None:
    damaged = bytearray(_chunk(recs))
    for _ in range(data.draw(st.integers(1, 3))):
        at = data.draw(st.integers(0, len(damaged) - 1))
        damaged[at] ^= 1 << data.draw(st.integers(0, 7))
    ours, last = _ours(bytes(damaged))
    if ours and ours[-1] == "error":  # stricter than the stock reader is allowed; the records
        ours = ours[:-1]  # before the error must still be the stock reader's
    assert _stock(bytes(damaged[:last])) == ours


def test_a_message_shorter_than_its_fields_is_an_error() -> None:
    data = bytearray(_chunk([mr.Message(1, 2, b"abc", 3, 4)]))
    struct.pack_into("<Q", data, 1, 10)
    with pytest.raises(Bad, match=r"MESSAGE\) record declares 10 bytes but its fields fill 22"):
        list(chunk_records(bytes(data[:19]), DEFAULT_LIMITS))


def test_opcodes_not_allowed_in_a_chunk_are_errors_and_application_opcodes_are_skipped() -> None:
    msg = _chunk([mr.Message(1, 2, b"abc", 3, 4)])
    app = bytes([0x81]) + struct.pack("<Q", 3) + b"xyz"
    got = [rec for _o, _e, rec in chunk_records(app + msg + app, DEFAULT_LIMITS)]
    assert got == [RawMessage(1, 4, 2, 3, b"abc")]
    footer = _chunk([mr.DataEnd(0)])
    with pytest.raises(Bad, match=r"record type 0x0f \(DATA_END\) is not allowed in a chunk"):
        list(chunk_records(msg + footer, DEFAULT_LIMITS))


@settings(max_examples=200, deadline=None)
@given(u16, st.lists(st.tuples(u64, u64), max_size=200))
def test_message_index_entries_are_what_the_stock_reader_reads(
    channel_id: int, entries: list[tuple[int, int]]
) -> None:
    body = _chunk([mr.MessageIndex(channel_id, entries)])[9:]
    stock = mr.MessageIndex.read(ReadDataStream(io.BytesIO(body)))
    assert _message_index(body) == stock == mr.MessageIndex(channel_id, entries)


@pytest.mark.parametrize("declared", [8, 24, 40, 1 << 31])
def test_message_index_entries_must_fill_the_record(declared: int) -> None:
    body = bytearray(_chunk([mr.MessageIndex(3, [(1, 2), (3, 4)])])[9:])
    struct.pack_into("<I", body, 2, declared)
    with pytest.raises(ValueError, match=f"its entries declare {declared} bytes, but 32 follow"):
        _message_index(bytes(body))
    with pytest.raises(ValueError, match="shorter than its 6 bytes"):
        _message_index(bytes(body[:5]))
