"""The integrity campaign: damaged episodes, ours and stock-written, against every reader.

Each case makes ``validate``, the stage reader (:class:`edopipe.io.episodes.Episode`), the ingest
reader (:meth:`McapFile.walk`) and ``info`` either fail with an EdopipeError naming the file
and a byte offset, or read exactly the original messages: every single-bit flip outside chunk
data, random flips inside chunk data, truncations, decompression bombs (peak memory measured
in a subprocess) and lying record, chunk and index lengths.
"""

from __future__ import annotations

import functools
import re
import struct
import subprocess
import sys
import tempfile
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import lz4.frame
import numpy as np
import pytest
import zstandard
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from edopipe.core.records import METADATA_NAME, Environment, EpisodeMeta, Source
from edopipe.core.series import ActionSeries, WrenchSeries
from edopipe.errors import EdopipeError
from edopipe.io import episodes
from edopipe.io.descriptors import file_descriptor_set
from edopipe.io.mcapfile import McapFile
from edopipe.io.mcapinfo import info, validate

pytestmark = pytest.mark.slow  # the integrity campaign: `make check` leaves it to `make test`

Messages = dict[str, list[tuple[int, bytes]]]
_T = np.arange(1, 6, dtype=np.int64) * 1_000_000
_CASES = ("ours", "stock-lz4", "stock-zstd")
_SLOW = [HealthCheck.function_scoped_fixture, HealthCheck.too_slow]


def _series() -> tuple[WrenchSeries, ActionSeries]:
    rng = np.random.default_rng(3)
    w = WrenchSeries("a", "ft_a", _T, rng.normal(size=(5, 3)), rng.normal(size=(5, 3)))
    a = ActionSeries("force", _T[::2], np.array([0.0, 0.5, 1.0]), np.arange(3), 3, 1.0)
    return w, a


_META = EpisodeMeta("s1", Source.SIM, Environment.PULL, physical={"elastic_stiffness": 10.0})


def _write_ours(path: Path) -> Path:
    w, a = _series()
    return episodes.write(path, _META, wrenches=[w], actions=a, overwrite=True)


def _write_stock(path: Path, compression: CompressionType, *, bomb: bool = False) -> Path:
    """An episode written by the stock writer as it comes: metadata last, channels in chunks.

    ``bomb``: every chunk is compressed with 512 MiB of zeros after its records, while it
    declares its honest size and CRC (a decompression bomb with consistent CRCs and summary).
    """
    w, a = _series()
    with path.open("wb") as f:
        writer = Writer(f, compression=compression, enable_data_crcs=True)
        writer.start()
        ids = {}
        for topic, series in (("/wrench/a", w), ("/action", a)):
            sid = writer.register_schema(
                series.SCHEMA, "protobuf", file_descriptor_set(series.SCHEMA)
            )
            ids[topic] = (writer.register_channel(topic, "protobuf", sid), series)
        if bomb:
            _compress_with_bomb(True)
        try:
            for cid, series in ids.values():
                for t, data in series.encode():
                    writer.add_message(cid, t, data, t)
                writer.flush()
            writer.add_metadata(METADATA_NAME, _META.to_mcap())
            writer.finish()
        finally:
            _compress_with_bomb(False)
    return path


_REAL = {"lz4": lz4.frame.compress, "zstd": zstandard.compress}


def _compress_with_bomb(on: bool) -> None:
    """Make the stock writer compress every chunk with 512 MiB of zeros behind its records."""
    import mcap.writer as mw

    if not on:
        mw.lz4.frame.compress = _REAL["lz4"]  # type: ignore[union-attr]
        mw.zstandard.compress = _REAL["zstd"]  # type: ignore[union-attr]
        return

    def lz4_bomb(data: bytes) -> bytes:
        c = lz4.frame.LZ4FrameCompressor(block_linked=False)
        return c.begin() + c.compress(data) + _lz4_tail(_BOMB_MB) + c.flush()

    mw.lz4.frame.compress = lz4_bomb  # type: ignore[union-attr]
    mw.zstandard.compress = lambda data: _zstd(data, _BOMB_MB)  # type: ignore[union-attr]


def _original(path: Path) -> Messages:
    """The reference: every message, read by the stock reader alone."""
    out: Messages = {}
    with path.open("rb") as f:
        for _s, ch, m in make_reader(f).iter_messages():
            out.setdefault(ch.topic, []).append((m.log_time, m.data))
    return out


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[bytes, Messages]]:
    root = tmp_path_factory.mktemp("campaign")
    paths = {
        "ours": _write_ours(root / "ours.mcap"),
        "stock-lz4": _write_stock(root / "lz4.mcap", CompressionType.LZ4),
        "stock-zstd": _write_stock(root / "zstd.mcap", CompressionType.ZSTD),
    }
    return {k: (p.read_bytes(), _original(p)) for k, p in paths.items()}


@pytest.fixture
def scratch(tmp_path: Path) -> Iterator[Path]:
    """A folder in memory when the machine has one: tens of thousands of files are written."""
    shm = Path("/dev/shm")
    if not shm.is_dir():
        yield tmp_path
        return
    with tempfile.TemporaryDirectory(dir=shm, prefix="edopipe-campaign-") as d:
        yield Path(d)


_OFFSET = re.compile(r"byte \d+")


def _named(err: BaseException, path: Path) -> None:
    text = str(err)
    assert str(path) in text and _OFFSET.search(text), f"no file or offset in: {text}"


def _stage_read(path: Path) -> Messages:
    with episodes.open(path) as ep:
        got = {t: list(m) for t, m in ep.messages(ep.topics).items()}
        ep.wrenches()
        ep.actions()
        ep.content_hash()
    return got


def _ingest_read(path: Path) -> Messages:
    out: Messages = {}
    with McapFile(path) as f:
        for kind, rec in f.walk():
            if kind == "message":
                out.setdefault(f.channels[rec.channel_id].topic, []).append(
                    (rec.log_time, rec.data)
                )
    return {t: sorted(m, key=lambda x: x[0]) for t, m in out.items()}


def _info_read(path: Path) -> None:
    info(path)


def check_case(path: Path, want: Messages, *, with_info: bool = True) -> bool:
    """Every reader fails naming the file and offset, or reads exactly ``want``; True if damaged.

    The readers: the stages' (Episode), ingest's (McapFile.walk), ``info`` and ``validate``.
    """
    failed = False
    readers: list[Callable[[Path], Any]] = [_stage_read, _ingest_read]
    if with_info:
        readers.append(_info_read)
    for read in readers:
        try:
            got = read(path)
        except EdopipeError as err:
            _named(err, path)
            failed = True
            continue
        if got is not None:
            assert got == want, f"{read.__name__} read changed messages"
    problems = validate(path)
    for p in problems:
        assert p.path == path
    if not problems:
        assert _stage_read(path) == want, "validate passed a file that reads differently"
    return failed or bool(problems)


def _chunk_data_ranges(data: bytes, path: Path) -> list[tuple[int, int]]:
    path.write_bytes(data)
    with McapFile(path) as f:
        f.check()
        assert f._chunks is not None
        out = []
        for off, c in f._chunks.items():
            start = off + 9 + 8 + 8 + 8 + 4 + 4 + len(c.compression) + 8
            out.append((start, off + c.length))
    return out


@pytest.mark.parametrize("case", _CASES)
def test_the_originals_read_exactly(files: Any, case: str, tmp_path: Path) -> None:
    data, want = files[case]
    p = tmp_path / "x.mcap"
    p.write_bytes(data)
    assert not check_case(p, want)


def _flips_outside_chunk_data(data: bytes, scratch: Path, bits: Callable[[int], range]) -> None:
    want = _original(_write(scratch / "orig.mcap", data))
    inside = _chunk_data_ranges(data, scratch / "ranges.mcap")
    mask = np.ones(len(data), bool)
    for a, b in inside:
        mask[a:b] = False
    p = scratch / "f.mcap"
    missed = []
    buf = bytearray(data)
    for pos in np.flatnonzero(mask).tolist():
        for bit in bits(pos):
            buf[pos] ^= 1 << bit
            p.write_bytes(buf)
            buf[pos] ^= 1 << bit
            if not check_case(p, want, with_info=False):
                missed.append((pos, bit))
    # check_case asserts that an unnoticed flip changed nothing any reader read; none expected
    assert not missed, f"undetected flips at {missed[:5]}"


def test_every_single_bit_flip_outside_chunk_data_of_our_episode(scratch: Path) -> None:
    w, _a = _series()
    p = episodes.write(scratch / "one.mcap", _META, wrenches=[w])
    _flips_outside_chunk_data(p.read_bytes(), scratch, lambda pos: range(8))


@pytest.mark.parametrize("case", ["stock-lz4", "stock-zstd"])
def test_every_single_bit_flip_outside_chunk_data_of_stock_written_files(
    files: Any, case: str, scratch: Path
) -> None:
    _flips_outside_chunk_data(files[case][0], scratch, lambda pos: range(8))


def _write(p: Path, data: bytes) -> Path:
    p.write_bytes(data)
    return p


@settings(max_examples=300, deadline=None, suppress_health_check=_SLOW)
@given(data=st.data())
def test_random_flips_inside_chunk_data(files: Any, tmp_path: Path, data: st.DataObject) -> None:
    case = data.draw(st.sampled_from(_CASES))
    raw, want = files[case]
    ranges = _chunk_data_ranges(raw, tmp_path / "ranges.mcap")
    a, b = data.draw(st.sampled_from(ranges))
    pos = data.draw(st.integers(a, b - 1))
    buf = bytearray(raw)
    buf[pos] ^= 1 << data.draw(st.integers(0, 7))
    p = tmp_path / "f.mcap"
    p.write_bytes(buf)
    assert check_case(p, want), "a flip inside chunk data went unnoticed"


@settings(max_examples=300, deadline=None, suppress_health_check=_SLOW)
@given(data=st.data())
def test_truncations(files: Any, tmp_path: Path, data: st.DataObject) -> None:
    case = data.draw(st.sampled_from(_CASES))
    raw, want = files[case]
    n = data.draw(st.integers(0, len(raw) - 1))
    p = tmp_path / "t.mcap"
    p.write_bytes(raw[:n])
    assert check_case(p, want), "a truncated file read as complete"


# -- lying lengths, with every CRC recomputed so that only the structure can tell ----------------


def reseal(buf: bytearray, chunk_at: int | None = None) -> bytearray:
    """Recompute the chunk CRC (of an uncompressed chunk), the data-section and summary CRCs."""
    footer_at = len(buf) - 8 - 29
    summary_start, _offsets, _crc = struct.unpack_from("<QQI", buf, footer_at + 9)
    if chunk_at is not None:
        (clen,) = struct.unpack_from("<I", buf, chunk_at + 9 + 28)
        body = chunk_at + 9 + 32 + clen
        (dlen,) = struct.unpack_from("<Q", buf, body)
        crc = zlib.crc32(buf[body + 8 : body + 8 + dlen])
        struct.pack_into("<I", buf, chunk_at + 9 + 24, crc)
    data_end = summary_start - 13
    struct.pack_into("<I", buf, data_end + 9, zlib.crc32(buf[:data_end]))
    struct.pack_into("<I", buf, footer_at + 9 + 16, zlib.crc32(buf[summary_start : footer_at + 25]))
    return buf


def _layout(path: Path) -> tuple[McapFile, list[tuple[int, Any]]]:
    f = McapFile(path)
    f.check()
    assert f._chunks is not None
    return f, sorted(f._chunks.items())


def _lies(raw: bytes, path: Path) -> list[tuple[str, bytearray]]:
    f, chunks = _layout(path)
    meta_at = f.metadata_indexes[0].offset
    chunk_at, chunk = chunks[0]
    index_at = next(iter(chunk.index.values()))[0]
    summary_start = f.footer.summary_start
    ci_at = None
    pos = summary_start
    while pos < f.footer_at:
        op, length = struct.unpack_from("<BQ", raw, pos)
        if op == 0x08:
            ci_at = pos
            break
        pos += 9 + length
    f.close()
    assert ci_at is not None
    out = []

    def lie(name: str, at: int, fmt: str, delta: int, chunk: int | None = None) -> None:
        for d in (delta, -delta):
            buf = bytearray(raw)
            (v,) = struct.unpack_from(fmt, buf, at)
            struct.pack_into(fmt, buf, at, (v + d) % (1 << (8 * struct.calcsize(fmt))))
            out.append((f"{name} {d:+d}", reseal(buf, chunk)))

    lie("metadata record length", meta_at + 1, "<Q", 1)
    lie("chunk record length", chunk_at + 1, "<Q", 1)
    lie("chunk records length", chunk_at + 9 + 32 + len(chunk.compression), "<Q", 1)
    lie("chunk uncompressed size", chunk_at + 9 + 16, "<Q", 1)
    lie("message index record length", index_at + 1, "<Q", 1)
    lie("message index entries length", index_at + 9 + 2, "<I", 16)
    lie("chunk index chunk length", ci_at + 9 + 16 + 8, "<Q", 1)
    lie("chunk index offset", ci_at + 9 + 16, "<Q", 1)
    lie("summary record length", summary_start + 1, "<Q", 1)
    if chunk.compression == "":
        # a message record inside the chunk, its chunk CRC recomputed too
        body = chunk_at + 9 + 32 + len(chunk.compression) + 8
        at = body
        while raw[at] != 0x05:
            at += 9 + struct.unpack_from("<Q", raw, at + 1)[0]
        lie("message record length in a chunk", at + 1, "<Q", 1, chunk_at)
        lie("message record length in a chunk, by 8", at + 1, "<Q", 8, chunk_at)
        buf = bytearray(raw)
        buf[at] = 0x10  # an opcode the specification does not allow in a chunk
        out.append(("unknown opcode in a chunk", reseal(buf, chunk_at)))
    buf = bytearray(raw)
    buf[index_at] = 0x10  # an opcode the specification does not allow in the data section
    out.append(("unknown opcode in the data section", reseal(buf)))
    buf = bytearray(raw)
    buf[index_at] = 0x01  # a second header
    out.append(("header in the data section", reseal(buf)))
    return out


@pytest.mark.parametrize("case", [*_CASES, "stock-none"])
def test_lying_lengths_are_caught(files: Any, case: str, tmp_path: Path) -> None:
    if case == "stock-none":
        p0 = _write_stock(tmp_path / "none.mcap", CompressionType.NONE)
        raw, want = p0.read_bytes(), _original(p0)
    else:
        raw, want = files[case]
    src = tmp_path / "src.mcap"
    src.write_bytes(raw)
    p = tmp_path / "lie.mcap"
    for name, buf in _lies(raw, src):
        p.write_bytes(buf)
        assert check_case(p, want), f"{case}: {name} went unnoticed"


# -- decompression bombs, in a subprocess whose peak memory is measured ---------------------------


_BOMB_MB = 512


def _zstd(data: bytes, mb: int) -> bytes:
    """One zstd frame of unknown size: ``data``, then ``mb`` MiB of zeros."""
    c = zstandard.ZstdCompressor().compressobj()
    step = b"\0" * (1 << 20)
    return c.compress(data) + b"".join(c.compress(step) for _ in range(mb)) + c.flush()


@functools.cache
def _lz4_tail(mb: int) -> bytes:
    """lz4 blocks (independent) of ``mb`` MiB of zeros, to continue a frame with."""
    c = lz4.frame.LZ4FrameCompressor(block_linked=False)
    c.begin()
    step = b"\0" * (1 << 20)
    return b"".join(c.compress(step) for _ in range(mb))


_PROBE = r"""
import sys, tracemalloc
from pathlib import Path
from edopipe.io import episodes
from edopipe.errors import EdopipeError
from edopipe.io.mcapinfo import info, validate
from edopipe.io.mcapfile import McapFile
tracemalloc.start()
for name in sys.argv[1:]:
    p = Path(name)
    problems = validate(p)
    assert problems, f"{p}: the bomb validated"
    for read in (
        lambda: list(episodes.open(p).messages(["/wrench/a", "/action"]).values()),
        lambda: list(McapFile(p).walk()),
        lambda: list(McapFile(p).walk(salvage=True)),
        lambda: info(p),
    ):
        try:
            read()
        except EdopipeError as err:
            assert str(p) in str(err) and "byte" in str(err), str(err)
# VmHWM: this process's own peak RSS (ru_maxrss would carry the parent's over fork + exec)
hwm = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM"))
print(tracemalloc.get_traced_memory()[1], hwm)
"""


def test_decompression_bombs_stay_under_200_mb(tmp_path: Path) -> None:
    paths = []
    for comp, kind in ((CompressionType.LZ4, "lz4"), (CompressionType.ZSTD, "zstd")):
        p = _write_stock(tmp_path / f"bomb-{kind}.mcap", comp, bomb=True)
        paths.append(p)
        # the same bomb, declaring 2^40 bytes
        buf = bytearray(p.read_bytes())
        f, chunks = _layout(p)
        f.close()
        chunk_at = chunks[0][0]
        struct.pack_into("<Q", buf, chunk_at + 9 + 16, 1 << 40)
        huge = tmp_path / f"bomb-{kind}-huge.mcap"
        huge.write_bytes(reseal(buf))
        paths.append(huge)
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, *map(str, paths)],
        capture_output=True,
        text=True,
        check=False,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    traced, rss_kb = map(int, out.stdout.split())
    assert traced < 50 << 20, f"Python allocations peaked at {traced / 1e6:.0f} MB"
    assert rss_kb < 200 << 10, f"the process peaked at {rss_kb / 1e3:.0f} MB"
