"""What a salvage pass over a damaged MCAP file (:meth:`edopipe.io.mcapfile.McapFile.walk`)
lost and kept, counted per topic, and the bounded read of a chunk cut off by the end of the file.

The stock ``mcap`` reader has no salvage: it stops at the first bad record. This module keeps
the accounting that tells a user what a damaged recording still holds."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from mcap import records as mr
from mcap.opcode import Opcode

from edopipe.io.mcaprecords import PARSE_ERRORS, Bad, Limits, View, decompress_chunk


@dataclass
class Loss:
    """What a salvage pass could not recover, and what it kept (messages per topic)."""

    offset: int
    reason: str
    lost_bytes: int
    lost_messages: int = 0
    unknown_tail: bool = False
    lost: dict[str, int] = field(default_factory=dict)
    kept: dict[str, int] | None = None  # set on the last loss of a file: every message kept
    unproven_metadata: bool = False  # the data-section CRC fails: metadata records unproven

    def describe(self) -> str:
        """One sentence for the user."""
        if self.unknown_tail:
            lost = "an unknown number of messages after it"
            if self.lost_messages:
                lost = f"{self.lost_messages} message(s) and an unknown number after them"
        else:
            lost = f"{self.lost_messages} message(s)"
        if self.lost:
            lost += " (" + ", ".join(f"{t}: {n}" for t, n in sorted(self.lost.items())) + ")"
        text = f"{self.reason} at byte {self.offset}; lost {lost}"
        if self.kept is not None:
            kept = sum(self.kept.values())
            per = ", ".join(f"{t}: {n}" for t, n in sorted(self.kept.items()))
            text += f"; kept {kept} message(s)" + (f" ({per})" if per else "")
        return text


def count_lost(loss: Loss, channels: Mapping[int, Any], channel_id: int, n: int) -> None:
    """Add ``n`` lost messages of ``channel_id`` (named by its topic, when known) to ``loss``."""
    c = channels.get(channel_id)
    topic = c.topic if c else f"channel {channel_id}"
    loss.lost[topic] = loss.lost.get(topic, 0) + n
    loss.lost_messages += n


def finish_losses(
    found: list[Loss], kept: Mapping[int, int], channels: Mapping[int, Any], stats: Any
) -> None:
    """Exact lost counts of the tail from an intact summary's ``stats`` (None: none); the kept
    counts per topic on the last loss."""
    tail = found[-1]
    if tail.unknown_tail and stats is not None:
        counted: dict[int, int] = dict(kept)
        by_topic = {c.topic: cid for cid, c in channels.items()}
        for loss in found[:-1]:
            for topic, n in loss.lost.items():
                cid = by_topic.get(topic, -1)
                counted[cid] = counted.get(cid, 0) + n
        for cid, n in stats.channel_message_counts.items():
            if n > counted.get(cid, 0):
                count_lost(tail, channels, cid, n - counted.get(cid, 0))
        tail.unknown_tail = False
    tail.kept = {}
    for cid, n in kept.items():
        c = channels.get(cid)
        tail.kept[c.topic if c else f"channel {cid}"] = n


def cut_chunk_data(mm: Any, pos: int, size: int, limits: Limits) -> bytes | None:
    """The decompressed start of a chunk record at ``pos`` that the end of the file cut off,
    bounded by ``limits``; None when no chunk starts there or its head is unreadable."""
    if pos >= size or mm[pos] != Opcode.CHUNK:
        return None
    body = mm[pos + 9 :]
    try:
        view = View(body, 0, len(body))
        head = [view.read(8), view.read(8), view.read(8), view.read(4)]
        declared = int.from_bytes(head[2], "little")
        clen = int.from_bytes(view.read(4), "little")
        if clen > 16:
            return None
        comp = view.read(clen).decode()
        view.read(8)
        fake = mr.Chunk(comp, bytes(body[view.pos :]), 0, 0, 0, declared)
        data: bytes = decompress_chunk(fake, limits, partial=True)
    except (Bad, *PARSE_ERRORS):
        return None
    return data
