"""rosbag2 bags compressed with zstd in ``file`` and ``message`` mode, written by rosbags' own
writer: read like the same recording uncompressed, and bounded against decompression bombs."""

from __future__ import annotations

import io
import tempfile
import tracemalloc
from collections.abc import Callable, Iterator
from functools import lru_cache
from pathlib import Path
from typing import Any

import pytest
import zstandard
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.rosbag2 import Writer as Writer2

from edopipe.errors import CorruptFileError, InputError
from edopipe.ingest import IngestOptions, SampleInfo, ingest_one
from edopipe.ingest import compression as comp
from edopipe.ingest.base import ConvertReport
from edopipe.ingest.ros import CLOUD_TYPE, ros2_typestore
from edopipe.io import episodes
from edopipe.io.mcapfile import Limits

from . import rosfixtures as fx

TS2 = ros2_typestore()
MB = 1 << 20
BOMB = 64 * MB  # what a bomb decompresses to; its compressed bytes are a few kilobytes
SMALL = Limits(max_message_bytes=MB, max_bag_file_bytes=MB)
STORAGES = ("mcap", "sqlite3")
SUFFIX = {"mcap": "mcap", "sqlite3": "db3"}


def write_bag(
    path: Path, messages: list[fx.Message], storage: str, mode: str | None = None
) -> Path:
    """A rosbag2 folder written by rosbags, zstd-compressed in ``mode`` (None: uncompressed)."""
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    w = Writer2(path, version=9, storage_plugin=plugin)
    if mode:
        w.set_compression(CompressionMode[mode.upper()], CompressionFormat.ZSTD)
    with w:
        conns: dict[tuple[str, str], Any] = {}
        for m in messages:
            if (m.topic, m.msgtype) not in conns:
                conns[m.topic, m.msgtype] = w.add_connection(m.topic, m.msgtype, typestore=TS2)
            w.write(conns[m.topic, m.msgtype], m.log_ns, TS2.serialize_cdr(m.msg, m.msgtype))
    return path


def edit_metadata(bag: Path, old: str, new: str) -> None:
    path = bag / "metadata.yaml"
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new))


@lru_cache(maxsize=2)
def zeros_frame(n: int, *, declare: bool) -> bytes:
    """One zstd frame of ``n`` zero bytes, compressed piecewise (the test never holds ``n``)."""
    out = io.BytesIO()
    cctx = zstandard.ZstdCompressor(write_content_size=declare)
    with cctx.stream_writer(out, size=n if declare else -1, closefd=False) as w:
        zeros = bytes(MB)
        for _ in range(n // MB):
            w.write(zeros)
    return out.getvalue()


def ingest(bag: Path, tmp_path: Path, **opts: Any) -> tuple[Path, ConvertReport]:
    out = tmp_path / f"out_{bag.parent.name}"
    return ingest_one(bag, out, SampleInfo(sample_id="s1"), IngestOptions(**opts))


@pytest.fixture
def temp_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """Where tempfile puts temporary folders during the test; it must be empty afterwards."""
    root = tmp_path / "tmp"
    root.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(root))
    yield root
    assert list(root.iterdir()) == []


@pytest.fixture
def copies(monkeypatch: pytest.MonkeyPatch) -> list[Path]:
    """The decompressed copies made, each checked to exist once it is written."""
    made: list[Path] = []
    real = comp._decompress_file

    def spy(folder: Path, src: Path, dst: Path, limit: int) -> None:
        made.append(dst)
        real(folder, src, dst, limit)
        assert dst.is_file() and dst.parent.name.startswith("edopipe-bag-")

    monkeypatch.setattr(comp, "_decompress_file", spy)
    return made


def refused(fn: Callable[[], Any], error: type[Exception], match: str) -> int:
    """Check that ``fn`` raises ``error`` matching ``match``; return the peak Python memory it
    allocated meanwhile (bytes objects included)."""
    tracemalloc.start()
    try:
        with pytest.raises(error, match=match):
            fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


# -- compressed bags read like plain ones ---------------------------------------------------------


@pytest.mark.parametrize("storage", STORAGES)
@pytest.mark.parametrize("mode", ["file", "message"])
def test_compressed_bag_reads_like_the_plain_one(
    tmp_path: Path, temp_root: Path, copies: list[Path], storage: str, mode: str
) -> None:
    msgs = fx.recording(TS2, clouds=4, points=300)
    plain = write_bag(tmp_path / "plain" / "rec", msgs, storage)
    packed = write_bag(tmp_path / "packed" / "rec", msgs, storage, mode)
    name = f"rec.{SUFFIX[storage]}"
    meta = (packed / "metadata.yaml").read_text()
    assert f"compression_mode: {mode}" in meta and "compression_format: zstd" in meta
    assert (packed / (f"{name}.zstd" if mode == "file" else name)).is_file()

    want, want_report = ingest(plain, tmp_path)
    got, report = ingest(packed, tmp_path)
    assert report.messages == want_report.messages == len(msgs)
    assert report.as_config() == want_report.as_config()
    with episodes.open(want) as a, episodes.open(got) as b:
        assert b.content_hash() == a.content_hash()
        clouds = list(b.clouds())
        assert len(clouds) == 4
        assert (clouds[3].points == fx.cloud_points(3, 300)).all()
        assert len(b.wrenches()["ft_left"]) == 20
    # file mode decompressed each storage file into a temporary folder, now removed
    assert [p.name for p in copies] == ([name] if mode == "file" else [])
    assert not any(p.exists() or p.parent.exists() for p in copies)


def test_damage_inside_the_decompressed_file(tmp_path: Path, temp_root: Path) -> None:
    """A valid zstd frame of a cut MCAP: errors name the bag's file, salvage counts the loss."""
    msgs = fx.recording(TS2, clouds=10, points=4000)
    bag = write_bag(tmp_path / "packed" / "rec", msgs, "mcap", "file")
    path = bag / "rec.mcap.zstd"
    plain = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(path.read_bytes())).read()
    path.write_bytes(zstandard.ZstdCompressor().compress(plain[: len(plain) * 6 // 10]))
    with pytest.raises(
        CorruptFileError, match=r"packed/rec/rec\.mcap\.zstd \(decompressed\): corrupt MCAP at"
    ) as info:
        ingest(bag, tmp_path)
    assert "edopipe-bag-" not in str(info.value)
    _, report = ingest(bag, tmp_path, salvage=True)
    (loss,) = report.losses
    assert 1 <= report.clouds < 10 and not loss.unknown_tail  # counted from metadata.yaml
    assert report.messages + loss.lost_messages == len(msgs)


# -- decompression bombs --------------------------------------------------------------------------


@pytest.mark.parametrize("storage", STORAGES)
@pytest.mark.parametrize("declare", [False, True])
def test_file_mode_bomb_is_stopped_at_the_limit(
    tmp_path: Path, temp_root: Path, copies: list[Path], storage: str, declare: bool
) -> None:
    bag = write_bag(tmp_path / "packed" / "rec", fx.recording(TS2), storage, "file")
    name = f"rec.{SUFFIX[storage]}.zstd"
    (bag / name).write_bytes(zeros_frame(BOMB, declare=declare))
    assert (bag / name).stat().st_size < 8 << 10
    why = rf"\(its frame 1 declares {BOMB} bytes\)" if declare else r"\(its frame 1 was stopped"
    peak = refused(
        lambda: ingest(bag, tmp_path, limits=SMALL),
        InputError,
        rf"packed/rec: the storage file {name} decompresses to more than {MB} bytes "
        rf"{why}.*Limits\.max_bag_file_bytes; it is refused as a possible decompression bomb",
    )
    assert peak < 4 * MB  # 64 MiB were promised; nothing near that was allocated
    assert len(copies) == 1 and not copies[0].exists()


@pytest.mark.parametrize("storage", STORAGES)
@pytest.mark.parametrize("declare", [True, False])
def test_message_mode_bomb_is_refused_before_allocation(
    tmp_path: Path, temp_root: Path, storage: str, declare: bool
) -> None:
    """Every payload is a zstd frame; the second cloud's frame decompresses to 64 MiB."""
    msgs = fx.recording(TS2)
    clouds = [m for m in msgs if m.msgtype == CLOUD_TYPE]
    cctx = zstandard.ZstdCompressor()
    items = [
        (
            m.topic,
            m.msgtype,
            m.log_ns,
            zeros_frame(BOMB, declare=declare)
            if m is clouds[1]
            else cctx.compress(TS2.serialize_cdr(m.msg, m.msgtype)),
        )
        for m in msgs
    ]
    bag = fx.write_ros2_raw(tmp_path / "packed" / "rec", items, storage)
    edit_metadata(bag, "compression_format: ''", "compression_format: zstd")
    edit_metadata(bag, "compression_mode: ''", "compression_mode: message")
    where = "packed/rec/rec.mcap" if storage == "mcap" else "packed/rec"
    why = rf"its frame 1 declares {BOMB} bytes" if declare else r"its frame 1 was stopped there"
    peak = refused(
        lambda: ingest(bag, tmp_path, limits=SMALL),
        InputError,
        rf"{where}: the {CLOUD_TYPE} message on /camera/points at log time "
        rf"{clouds[1].log_ns} ns: the zstd-compressed payload decompresses to more than {MB} "
        rf"bytes \({why}\), the limit Limits\.max_message_bytes; .* raise Limits\.max_message",
    )
    assert peak < 4 * MB
    # with the default limit the same bag is read: 64 MiB of zeros is no valid cloud, though
    with pytest.raises(CorruptFileError, match=r"at log time \d+ ns does not deserialise"):
        ingest(bag, tmp_path)


# -- damage and unsupported formats ---------------------------------------------------------------


@pytest.mark.parametrize("storage", STORAGES)
def test_truncated_or_foreign_storage_file(tmp_path: Path, temp_root: Path, storage: str) -> None:
    bag = write_bag(tmp_path / "packed" / "rec", fx.recording(TS2), storage, "file")
    path = bag / f"rec.{SUFFIX[storage]}.zstd"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 20])
    with pytest.raises(
        CorruptFileError,
        match=rf"packed/rec: the storage file {path.name} is not valid zstd data \(the zstd data "
        r"ends inside .*; it is truncated\).*the bag is damaged: copy it again",
    ):
        ingest(bag, tmp_path)
    path.write_bytes(b"SQLite format 3\0" + bytes(200))
    with pytest.raises(CorruptFileError, match=r"does not start with the zstd magic number"):
        ingest(bag, tmp_path)


def test_damaged_message_frame(tmp_path: Path, temp_root: Path) -> None:
    bag = write_bag(tmp_path / "packed" / "rec", fx.recording(TS2), "sqlite3")
    edit_metadata(bag, "compression_format: ''", "compression_format: zstd")
    edit_metadata(bag, "compression_mode: ''", "compression_mode: message")
    with pytest.raises(
        CorruptFileError,
        match=r"packed/rec: the \S+ message on \S+ at log time \d+ ns: the payload is not a valid "
        r"zstd frame .*compressed in 'message' mode; the recording is damaged",
    ):
        ingest(bag, tmp_path)


@pytest.mark.parametrize(
    ("fmt", "shown"), [("lz4", "the format 'lz4'"), ("", "no compression_format in metadata")]
)
@pytest.mark.parametrize("mode", ["file", "message"])
def test_unknown_compression_format(tmp_path: Path, fmt: str, shown: str, mode: str) -> None:
    bag = write_bag(tmp_path / "packed" / "rec", fx.recording(TS2), "mcap", mode)
    edit_metadata(bag, "compression_format: zstd", f"compression_format: '{fmt}'")
    with pytest.raises(
        InputError,
        match=rf"packed/rec: the bag is compressed in '{mode}' mode with {shown}.*; edopipe reads "
        r"only zstd in 'file' or 'message' mode .*`ros2 bag convert`",
    ):
        ingest(bag, tmp_path)


# -- the bounded decompressor itself --------------------------------------------------------------


def test_inflate_frames_checksums_and_skippable_frames() -> None:
    a, b = bytes(range(256)) * 2000, b"cloth" * 70000
    cobj = zstandard.ZstdCompressor(write_content_size=False).compressobj()
    data = (
        zstandard.ZstdCompressor(write_checksum=True).compress(a)
        + (0x184D2A5A).to_bytes(4, "little")  # a skippable frame of 3 bytes
        + (3).to_bytes(4, "little")
        + b"xyz"
        + cobj.compress(b)
        + cobj.flush()
    )
    out = io.BytesIO()
    assert comp.inflate(io.BytesIO(data), out, len(a) + len(b)) == len(a) + len(b)
    assert out.getvalue() == a + b
    with pytest.raises(comp.TooLarge, match="its frame 2 was stopped there"):
        comp.inflate(io.BytesIO(data), io.BytesIO(), len(a) + len(b) - 1)
    with pytest.raises(comp.TooLarge, match=f"its frame 1 declares {len(a)} bytes"):
        comp.inflate(io.BytesIO(data), io.BytesIO(), len(a) - 1)
    for cut in (3, 10, len(data) - 3):
        with pytest.raises((EOFError, ValueError, zstandard.ZstdError)):
            comp.inflate(io.BytesIO(data[:cut]), io.BytesIO(), 10 * MB)
    with pytest.raises(ValueError, match="holds no zstd frame"):
        comp.inflate(io.BytesIO(b""), io.BytesIO(), MB)


def test_default_limit_for_decompressed_bag_files() -> None:
    assert Limits().max_bag_file_bytes == 64 << 30
    assert Limits(500, 500).max_bag_file_bytes == 64 << 30
