"""The MCAP writer's batch path: same messages, chunks and indexes as one message at a time."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from edopipe.io.mcapfile import McapFile
from edopipe.io.mcapwriter import McapWriter
from edopipe.payloads import Payloads


def _write(path: Path, batch: bool, chunk_size: int, by_time: bool = False) -> None:
    rng = np.random.default_rng(1)
    topics = {"/a": 300, "/b": 200}
    with path.open("wb") as f:
        w = McapWriter(f, library="test", chunk_size=chunk_size)
        sid = w.register_schema("s", "", b"")
        cids, times, payloads = [], [], []
        for topic, n in topics.items():
            cid = w.register_channel(topic, "raw", sid)
            for i in range(n):
                cids.append(cid)
                times.append(1000 + 7 * i + cid)
                payloads.append(rng.bytes(int(rng.integers(0, 90))))
        if by_time:  # channels interleaved message by message
            order = np.argsort(times, kind="stable")
            cids = [cids[i] for i in order]
            times = [times[i] for i in order]
            payloads = [payloads[i] for i in order]
        if batch:
            p = Payloads.from_lists(times, payloads)
            w.add_batch(np.array(cids), p.t_ns, p.data, p.offsets[:-1], p.lengths, group="light")
        else:
            w.add_messages(zip(cids, times, payloads, strict=True), group="light")
        w.finish()


@pytest.mark.parametrize("by_time", [False, True])
@pytest.mark.parametrize("chunk_size", [1 << 20, 4096, 1])
def test_batch_writes_the_same_file_as_single_messages(
    tmp_path: Path, chunk_size: int, by_time: bool
) -> None:
    one, many = tmp_path / "one.mcap", tmp_path / "many.mcap"
    _write(one, batch=False, chunk_size=chunk_size, by_time=by_time)
    _write(many, batch=True, chunk_size=chunk_size, by_time=by_time)
    assert one.read_bytes() == many.read_bytes()


def test_batch_file_reads_with_the_stock_reader_and_ours(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    _write(path, batch=True, chunk_size=4096)
    stock = list(make_reader(io.BytesIO(path.read_bytes())).iter_messages())
    assert len(stock) == 500
    assert [m.sequence for _, c, m in stock if c.topic == "/b"] == list(range(200))
    with McapFile(path) as f:
        assert f.statistics is not None and f.statistics.message_count == 500
        assert len(f.chunk_indexes) > 1
        assert sorted(m.data for m in f.iter_messages()) == sorted(m.data for _, _, m in stock)
