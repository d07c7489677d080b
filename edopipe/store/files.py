"""File records: each file's size, SHA-256 and per-block checksums, and checking files against them.

A record holds, per block of ``BLOCK_SIZE`` bytes, a short hash and two checksums that locate a
single changed byte exactly, so :func:`check_files` names what changed, not only that something
did. Manifests (``manifest.json``) and dataset cards (``dataset.json``) carry these records.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from edopipe.errors import CorruptFileError

MANIFEST_NAME = "manifest.json"
"""The file record of a stage output in a store, written last in its folder."""
BLOCK_SIZE = 1 << 20
"""Bytes per verification block (the last block of a file may be shorter)."""
_PRIME = (1 << 31) - 1  # > BLOCK_SIZE, so a byte position is recoverable modulo it


@dataclass(frozen=True)
class Block:
    """One verification block: a short SHA-256 and two checksums that locate a changed byte."""

    sha: str
    s0: int
    s1: int


@dataclass(frozen=True)
class FileEntry:
    """A file's size, SHA-256 and verification blocks."""

    size: int
    sha256: str
    blocks: tuple[Block, ...] = ()

    def to_json(self) -> dict[str, Any]:
        """JSON-ready data."""
        return {
            "size": self.size,
            "sha256": self.sha256,
            "blocks": [[b.sha, b.s0, b.s1] for b in self.blocks],
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any], *, where: str) -> FileEntry:
        """Parse; raise CorruptFileError on malformed data."""
        try:
            return cls(
                size=int(data["size"]),
                sha256=str(data["sha256"]),
                blocks=tuple(Block(str(b[0]), int(b[1]), int(b[2])) for b in data["blocks"]),
            )
        except (KeyError, TypeError, ValueError, IndexError) as err:
            raise CorruptFileError(
                f"{where}: a file record is malformed ({err}); the output cannot be checked, "
                "rebuild it."
            ) from err


def _block_sums(data: bytes) -> tuple[int, int]:
    x = np.frombuffer(data, np.uint8).astype(np.int64)
    s0 = int(x.sum()) % _PRIME
    s1 = int(np.dot(x, np.arange(1, len(x) + 1, dtype=np.int64))) % _PRIME
    return s0, s1


def _read_blocks(path: Path) -> Iterator[bytes]:
    with open(path, "rb") as f:
        while True:
            data = f.read(BLOCK_SIZE)
            if not data:
                return
            yield data


def sha256_file(path: Path) -> str:
    """SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    for data in _read_blocks(path):
        h.update(data)
    return h.hexdigest()


def file_entry(path: Path) -> FileEntry:
    """Hash a file: size, SHA-256 and its verification blocks."""
    h = hashlib.sha256()
    blocks = []
    size = 0
    for data in _read_blocks(path):
        h.update(data)
        size += len(data)
        s0, s1 = _block_sums(data)
        blocks.append(Block(hashlib.sha256(data).hexdigest()[:16], s0, s1))
    return FileEntry(size, h.hexdigest(), tuple(blocks))


def tree_files(root: Path, *, exclude: Iterable[str] = ()) -> list[str]:
    """Relative POSIX paths of every plain file under ``root``, sorted; hidden files skipped."""
    skip = set(exclude)
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in filenames:
            if name.startswith("."):
                continue
            rel = Path(dirpath, name).relative_to(root).as_posix()
            if rel not in skip:
                out.append(rel)
    return sorted(out)


def hash_files(root: Path, names: Iterable[str]) -> dict[str, FileEntry]:
    """File entries of ``names`` (relative paths) under ``root``."""
    return {n: file_entry(root / n) for n in sorted(names)}


def _locate(path: Path, rel: str, entry: FileEntry) -> list[str]:
    """Name the bytes of ``path`` that differ from ``entry``."""
    problems: list[str] = []
    size = path.stat().st_size
    if size != entry.size:
        problems.append(
            f"{rel}: {size} bytes, expected {entry.size} "
            f"({'truncated' if size < entry.size else 'bytes appended'})."
        )
    ranges: list[tuple[int, int, str]] = []
    for i, data in enumerate(_read_blocks(path)):
        if i >= len(entry.blocks):
            break
        want = entry.blocks[i]
        if hashlib.sha256(data).hexdigest()[:16] == want.sha:
            continue
        start = i * BLOCK_SIZE
        expected_len = min(BLOCK_SIZE, entry.size - start)
        if len(data) == expected_len:
            s0, s1 = _block_sums(data)
            d = (s0 - want.s0) % _PRIME
            if d:
                pos = (s1 - want.s1) * pow(d, -1, _PRIME) % _PRIME - 1
                delta = d - _PRIME if d > _PRIME // 2 else d
                if 0 <= pos < len(data) and 0 <= data[pos] - delta <= 255:
                    old = data[pos] - delta
                    fixed = data[:pos] + bytes([old]) + data[pos + 1 :]
                    if hashlib.sha256(fixed).hexdigest()[:16] == want.sha:
                        off = start + pos
                        ranges.append(
                            (
                                off,
                                off,
                                f"byte {off} (0x{off:x}) changed from 0x{old:02x} to "
                                f"0x{data[pos]:02x}",
                            )
                        )
                        continue
        end = start + len(data) - 1
        detail = f"bytes {start}-{end} (block {i}) changed"
        ranges.append((start, end, detail))
    if ranges:
        lo, hi, _ = ranges[0]
        first = f"at byte {lo}" if lo == hi else f"within bytes {lo}-{hi}"
        listed = "; ".join(r[2] for r in ranges[:5])
        more = f"; and {len(ranges) - 5} more blocks" if len(ranges) > 5 else ""
        problems.append(f"{rel}: the content changed, first difference {first}: {listed}{more}.")
    elif size == entry.size:
        problems.append(f"{rel}: the SHA-256 differs from the recorded {entry.sha256[:16]}...")
    return problems


def check_files(
    root: Path, files: Mapping[str, FileEntry], *, allowed: Iterable[str] | None = None
) -> list[str]:
    """Rehash ``files`` under ``root``; return one message per missing, changed or extra file.

    With ``allowed`` (the record files themselves: a manifest, a card), every other file under
    ``root`` that is not in ``files`` is reported as unexpected.
    """
    problems: list[str] = []
    for rel, entry in sorted(files.items()):
        path = root / rel
        if not path.is_file():
            problems.append(f"{rel} is missing.")
            continue
        if path.stat().st_size == entry.size and sha256_file(path) == entry.sha256:
            continue
        problems.extend(_locate(path, rel, entry))
    if allowed is not None:
        known = {*files, *allowed}
        for rel in tree_files(root):
            if rel not in known:
                problems.append(f"{rel} is not in the manifest (an unexpected file).")
    return problems
