"""Bounded reading of rosbag2 compression: zstd ``file`` mode (whole storage files) and ``message``
mode (every payload a zstd frame).

What the libraries lack: rosbags decompresses both modes with an unbounded ``zstd.decompress`` or
``copyfileobj``, so a few kilobytes can claim gigabytes of memory or disk. ``zstandard``'s one-shot
``decompress`` trusts a frame's declared size, and its stream readers and writers return a
truncated frame's output without an error. So :func:`inflate` walks the frames itself: it refuses a
frame that declares more than the limit before decoding it, then feeds the decoder one block at a
time (a zstd block decodes to at most 128 KiB), counts the output against the limit, and checks that
every frame ends (an incomplete one is damage, not a short file). The decoder's window is bounded by
zstd's default limit (128 MiB).

``file`` mode is decompressed into a private temporary folder (removed afterwards, also on error),
with a rewritten ``metadata.yaml`` that names the plain files; ``message`` mode on sqlite3 storage
gets such a folder too, of links to the storage files, so that rosbags does not decompress payloads
itself. Errors raised while the temporary copy is read name the original file.
"""

from __future__ import annotations

import copy
import io
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import zstandard

from edopipe.errors import CorruptFileError, InputError
from edopipe.io.mcapfile import Limits

__all__ = ["PlainBag", "TooLarge", "inflate", "message_unpacker", "plain_bag"]

_MAGIC = 0xFD2FB528
_SKIPPABLE, _SKIPPABLE_MASK = 0x184D2A50, 0xFFFFFFF0
_BLOCK_MAX = 128 << 10  # the most a zstd block may hold, compressed or decoded
_MAX_FRAME_HEADER = 18
_COPY_ERRORS = (ValueError, EOFError, zstandard.ZstdError)


class TooLarge(Exception):
    """Decompressed data that would pass its limit; says how much it declares or reached."""


def _exact(src: IO[bytes], n: int, what: str) -> bytes:
    data = src.read(n)
    if len(data) != n:
        raise EOFError(f"the zstd data ends inside {what}; it is truncated")
    return data


def inflate(src: IO[bytes], out: IO[bytes], limit: int) -> int:
    """Decompress every zstd frame of ``src`` into ``out``; return the number of bytes written.

    Raises :class:`TooLarge` before writing past ``limit`` bytes (before decoding a frame that
    declares more), and ValueError, EOFError or ``zstandard.ZstdError`` on damaged or cut data.
    """
    dctx = zstandard.ZstdDecompressor()
    total = frames = 0
    while head := src.read(4):
        if len(head) < 4:
            raise EOFError("the zstd data ends inside a frame's magic number; it is truncated")
        magic = int.from_bytes(head, "little")
        if magic & _SKIPPABLE_MASK == _SKIPPABLE:
            size = int.from_bytes(_exact(src, 4, "a skippable frame"), "little")
            src.seek(size, os.SEEK_CUR)
            continue
        if magic != _MAGIC:
            raise ValueError(f"frame {frames + 1} does not start with the zstd magic number")
        frames += 1
        header = head + src.read(_MAX_FRAME_HEADER - 4)
        size = zstandard.frame_header_size(header)
        params = zstandard.get_frame_parameters(header)  # ZstdError if the header is cut off
        declared = params.content_size
        if declared != zstandard.CONTENTSIZE_UNKNOWN and declared > limit - total:
            raise TooLarge(f"its frame {frames} declares {declared} bytes")
        src.seek(size - len(header), os.SEEK_CUR)
        dobj = dctx.decompressobj()
        dobj.decompress(header[:size])
        last = False
        while not last:
            block = _exact(src, 3, "a block header")
            word = int.from_bytes(block, "little")
            last, kind, n = bool(word & 1), (word >> 1) & 3, word >> 3
            if kind == 3 or n > _BLOCK_MAX:
                raise ValueError(f"frame {frames} holds a malformed block header")
            chunk = dobj.decompress(block + _exact(src, 1 if kind == 1 else n, "a block"))
            total += len(chunk)
            if total > limit:
                raise TooLarge(f"its frame {frames} was stopped there")
            out.write(chunk)
        if params.has_checksum:
            out.write(dobj.decompress(_exact(src, 4, "a frame checksum")))
        if not dobj.eof:
            raise ValueError(f"frame {frames} does not end after its last block")
    if not frames:
        raise ValueError("it holds no zstd frame")
    return total


def message_unpacker(limit: int) -> Callable[[Any, str], bytes]:
    """A function (payload, where) -> the decompressed payload, refusing more than ``limit``."""
    dctx = zstandard.ZstdDecompressor()
    setting = "Limits.max_message_bytes"

    def unpack(data: Any, where: str) -> bytes:
        try:
            declared = zstandard.frame_content_size(data)
            if 0 <= declared <= limit:  # the common single frame: decoded into exactly its size
                try:
                    return dctx.decompress(data, allow_extra_data=False)
                except zstandard.ZstdError:
                    pass  # several frames, or damage: the walk below tells which
            buf = io.BytesIO()
            inflate(io.BytesIO(data), buf, limit)
            return buf.getvalue()
        except TooLarge as err:
            raise InputError(
                f"{where}: the zstd-compressed payload decompresses to more than {limit} bytes "
                f"({err}), the limit {setting}; it is refused as a possible decompression bomb. "
                f"If the recording is genuine, raise {setting} in the ingest options."
            ) from err
        except _COPY_ERRORS as err:
            raise CorruptFileError(
                f"{where}: the payload is not a valid zstd frame ({err}), although the bag is "
                "compressed in 'message' mode; the recording is damaged: re-record or re-export it."
            ) from err

    return unpack


@dataclass(frozen=True)
class PlainBag:
    """A bag folder whose metadata.yaml names uncompressed storage files, and those files."""

    folder: Path
    files: tuple[Path, ...]
    counts: Mapping[str, int]


def _decompress_file(folder: Path, src: Path, dst: Path, limit: int) -> None:
    setting = "Limits.max_bag_file_bytes"
    try:
        with src.open("rb") as fin, dst.open("xb") as fout:
            inflate(fin, fout, limit)
    except TooLarge as err:
        raise InputError(
            f"{folder}: the storage file {src.name} decompresses to more than {limit} bytes "
            f"({err}), the limit {setting}; it is refused as a possible decompression bomb. If "
            f"the bag is genuine, raise {setting} in the ingest options."
        ) from err
    except _COPY_ERRORS as err:
        raise CorruptFileError(
            f"{folder}: the storage file {src.name} is not valid zstd data ({err}), although "
            "metadata.yaml says the bag is compressed in 'file' mode; the bag is damaged: copy it "
            "again or re-record it."
        ) from err
    except OSError as err:
        raise InputError(
            f"{folder}: cannot decompress the storage file {src.name} into {dst.parent} "
            f"({err.strerror}); free space there or point TMPDIR at a larger disk."
        ) from err


def _link(folder: Path, src: Path, dst: Path) -> None:
    try:
        try:
            dst.symlink_to(src.resolve())
        except OSError:  # a file system without links: copy
            shutil.copyfile(src, dst)
    except OSError as err:
        raise InputError(
            f"{folder}: cannot link or copy the storage file {src.name} into {dst.parent} "
            f"({err.strerror}); free space there or point TMPDIR at a larger disk."
        ) from err


def _rewritten(info: Mapping[str, Any], names: Sequence[str]) -> dict[str, Any]:
    """The metadata document with compression removed and ``names`` as the storage files."""
    out = copy.deepcopy(dict(info))
    out["compression_mode"], out["compression_format"] = "", ""
    out["relative_file_paths"] = list(names)
    files = [f for f in out.get("files") or [] if isinstance(f, dict) and "path" in f]
    for f in files:
        f["path"] = Path(str(f["path"])).name.removesuffix(".zstd")
    return {"rosbag2_bagfile_information": out}


@contextmanager
def plain_bag(
    folder: Path,
    info: Mapping[str, Any],
    files: Sequence[Path],
    counts: Mapping[str, int],
    mode: str,
    storage: str,
    limits: Limits,
) -> Iterator[PlainBag]:
    """The bag to read: itself, or a temporary folder with its files decompressed or linked.

    ``file`` mode: every storage file is decompressed (bounded by ``limits.max_bag_file_bytes``).
    ``message`` mode on sqlite3: links to the files, so rosbags leaves the payloads compressed.
    """
    if mode not in ("file", "message") or (mode == "message" and storage != "sqlite3"):
        yield PlainBag(folder, tuple(files), counts)
        return
    from ruamel.yaml import YAML

    with tempfile.TemporaryDirectory(prefix="edopipe-bag-") as tmp:
        root = Path(tmp)
        shown: dict[str, str] = {}
        plain: list[Path] = []
        for src in files:
            dst = root / (src.name.removesuffix(".zstd") if mode == "file" else src.name)
            if mode == "file":
                _decompress_file(folder, src, dst, limits.max_bag_file_bytes)
                shown[str(dst)] = f"{src} (decompressed)"
            else:
                _link(folder, src, dst)
                shown[str(dst)] = str(src)
            plain.append(dst)
        with (root / "metadata.yaml").open("w", encoding="utf-8") as fh:
            YAML(typ="safe", pure=True).dump(_rewritten(info, [p.name for p in plain]), fh)
        shown[str(root)] = str(folder)
        try:
            yield PlainBag(
                root, tuple(plain), {k.removesuffix(".zstd"): v for k, v in counts.items()}
            )
        except InputError as err:  # name the bag's own files, not the temporary copies
            text = str(err)
            for tmp_name, name in shown.items():
                text = text.replace(tmp_name, name)
            if text == str(err):
                raise
            raise type(err)(text) from err
