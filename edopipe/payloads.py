"""Many encoded messages of one topic as three arrays, and vectorised record packing.

Light channels hold thousands of small messages (a 1 kHz wrench is 3,000 per 3 s episode).
Handling them one Python object at a time costs microseconds per message in every stage that
copies, hashes or writes them; :class:`Payloads` keeps them as log times, one byte buffer and
offsets, and :func:`interleave` lays fixed-size headers and payloads out alternately with a few
numpy operations (MCAP message records, hash input).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

_RUN_MIN = 32  # records per run, on average, for the block copies to beat the byte mask (measured)


@dataclass(frozen=True, eq=False)
class Payloads:
    """Messages of one topic: log times (N,), payload bytes, and offsets (N + 1,) into them."""

    t_ns: NDArray[np.int64]
    data: NDArray[np.uint8]
    offsets: NDArray[np.int64]

    def __post_init__(self) -> None:
        n = len(self.t_ns)
        if self.offsets.shape != (n + 1,) or self.offsets[0] != 0:
            raise ValueError("offsets must have shape (N + 1,) and start at 0")
        if self.offsets[-1] != len(self.data):
            raise ValueError("the last offset must equal the payload size")

    @classmethod
    def from_lists(
        cls, t_ns: Sequence[int] | NDArray[np.int64], payloads: Sequence[bytes]
    ) -> Payloads:
        """Payloads from parallel lists of log times and payload bytes."""
        if len(t_ns) != len(payloads):
            raise ValueError("t_ns and payloads must have the same length")
        offsets = np.zeros(len(payloads) + 1, np.int64)
        np.cumsum(np.fromiter(map(len, payloads), np.int64, len(payloads)), out=offsets[1:])
        data = np.frombuffer(b"".join(payloads), np.uint8)
        return cls(np.array(t_ns, np.int64).reshape(-1), data, offsets)

    @classmethod
    def from_ranges(
        cls,
        t_ns: NDArray[np.int64],
        data: NDArray[np.uint8],
        starts: NDArray[np.int64],
        lengths: NDArray[np.int64],
    ) -> Payloads:
        """Payloads stamped ``t_ns`` of the byte ranges data[starts[i]:+lengths[i]], in order."""
        offsets = np.zeros(len(lengths) + 1, np.int64)
        np.cumsum(lengths, out=offsets[1:])
        return cls(t_ns, take(data, starts, lengths), offsets)

    @classmethod
    def concat(cls, batches: Sequence[Payloads]) -> Payloads:
        """Several Payloads one after another."""
        lengths = np.concatenate([b.lengths for b in batches])
        offsets = np.zeros(len(lengths) + 1, np.int64)
        np.cumsum(lengths, out=offsets[1:])
        return cls(
            np.concatenate([b.t_ns for b in batches]),
            np.concatenate([b.data for b in batches]),
            offsets,
        )

    @classmethod
    def from_pairs(cls, items: Iterable[tuple[int, bytes]]) -> Payloads:
        """Payloads from (log time, payload) pairs."""
        pairs = list(items)
        return cls.from_lists([t for t, _ in pairs], [d for _, d in pairs])

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def lengths(self) -> NDArray[np.int64]:
        """Payload size of each message."""
        return np.diff(self.offsets)

    def __iter__(self) -> Iterator[tuple[int, bytes]]:
        """(log time, payload) per message; slow, for callers that want objects."""
        buf = self.data.tobytes()
        off = self.offsets.tolist()
        for i, t in enumerate(self.t_ns.tolist()):
            yield t, buf[off[i] : off[i + 1]]

    def blobs(self) -> list[bytes]:
        """The payloads as one bytes object each, for decoders that take a sequence."""
        buf = self.data.tobytes()
        off = self.offsets.tolist()
        return [buf[a:b] for a, b in itertools.pairwise(off)]

    def strictly_increasing(self) -> bool:
        """True when the log times strictly increase."""
        return bool(np.all(np.diff(self.t_ns) > 0))


def interleave(
    heads: NDArray[np.uint8],
    data: NDArray[np.uint8],
    starts: NDArray[np.int64],
    lengths: NDArray[np.int64],
) -> NDArray[np.uint8]:
    """head[0] + data[starts[0]:+lengths[0]] + head[1] + ... as one byte array.

    ``heads`` is (N, H): one fixed-size header per record. Payloads may be taken from ``data``
    in any order. Runs of records whose payloads have one length and follow each other in
    ``data`` are copied as 2-D blocks; a 1 kHz stream has few runs (a varint changes width a
    few times a second), so that is a handful of block copies instead of a per-byte mask.
    """
    n, width = heads.shape
    ends = np.cumsum(width + lengths)
    out = np.empty(int(ends[-1]) if n else 0, np.uint8)
    if n == 0:
        return out
    first = ends - width - lengths  # where each record starts
    adjacent = starts[1:] == starts[:-1] + lengths[:-1]
    cut = np.flatnonzero((lengths[1:] != lengths[:-1]) | ~adjacent)
    if len(cut) * _RUN_MIN < n:
        bounds = [0, *(cut + 1).tolist(), n]
        for a, b in itertools.pairwise(bounds):
            size, at = int(lengths[a]), int(starts[a])
            block = out[int(first[a]) : int(ends[b - 1])].reshape(b - a, width + size)
            block[:, :width] = heads[a:b]
            block[:, width:] = data[at : at + (b - a) * size].reshape(b - a, size)
        return out
    head_at = (first[:, None] + np.arange(width)).ravel()
    is_payload = np.ones(len(out), bool)
    is_payload[head_at] = False
    out[head_at] = heads.ravel()
    total = int(lengths.sum())
    if adjacent.all():
        out[is_payload] = data[int(starts[0]) : int(starts[0]) + total]
    else:
        out[is_payload] = take(data, starts, lengths)
    return out


def take(
    data: NDArray[np.uint8], starts: NDArray[np.int64], lengths: NDArray[np.int64]
) -> NDArray[np.uint8]:
    """data[starts[0]:+lengths[0]] + data[starts[1]:+lengths[1]] + ... as one new array."""
    before = np.cumsum(lengths) - lengths
    src = np.arange(int(lengths.sum()), dtype=np.int64) + np.repeat(starts - before, lengths)
    return data[src]
