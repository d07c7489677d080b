"""Payloads and the vectorised record packing."""

from __future__ import annotations

from unittest import mock

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from edopipe import payloads as payloads_module
from edopipe.payloads import Payloads, interleave

messages = st.lists(st.binary(max_size=40), max_size=30)


# Runs of equal sizes, as a 1 kHz stream has them, so the block-copy path is drawn too.
runs = st.lists(st.tuples(st.integers(0, 6), st.integers(1, 40)), max_size=6).flatmap(
    lambda spec: st.tuples(
        *(st.lists(st.binary(min_size=k, max_size=k), min_size=r, max_size=r) for k, r in spec)
    ).map(lambda parts: [p for part in parts for p in part])
)


@given(
    payloads=st.one_of(messages, runs),
    width=st.integers(0, 5),
    data=st.data(),
    blocks=st.booleans(),
)
def test_interleave_equals_joining_headers_and_payloads(
    payloads: list[bytes], width: int, data: st.DataObject, blocks: bool
) -> None:
    batch = Payloads.from_lists(list(range(len(payloads))), payloads)
    heads = np.arange(len(payloads) * width, dtype=np.uint8).reshape(len(payloads), width)
    order = data.draw(
        st.one_of(st.just(list(range(len(payloads)))), st.permutations(range(len(payloads))))
    )
    starts = batch.offsets[:-1][list(order)] if payloads else batch.offsets[:0]
    lengths = batch.lengths[list(order)] if payloads else batch.lengths
    # blocks: every run is copied as a block; otherwise always the byte mask
    with mock.patch.object(payloads_module, "_RUN_MIN", 0 if blocks else 10**9):
        got = interleave(heads, batch.data, starts, lengths).tobytes()
    want = b"".join(heads[i].tobytes() + payloads[j] for i, j in enumerate(order))
    assert got == want


@given(payloads=messages)
def test_payloads_round_trip_pairs(payloads: list[bytes]) -> None:
    pairs = [(10 * i, p) for i, p in enumerate(payloads)]
    batch = Payloads.from_pairs(pairs)
    assert list(batch) == pairs
    assert len(batch) == len(pairs)
    assert [p for _, p in batch] == payloads
    assert batch.strictly_increasing()


@pytest.mark.parametrize(
    ("offsets", "match"),
    [([1, 2], r"offsets must have shape \(N \+ 1,\) and start at 0"), ([0, 5], "payload size")],
)
def test_inconsistent_offsets_are_refused(offsets: list[int], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Payloads(np.array([1]), np.zeros(2, np.uint8), np.array(offsets))


def test_blobs_split_the_buffer_at_the_offsets() -> None:
    p = Payloads.from_lists([1, 2, 3], [b"ab", b"", b"cde"])
    assert p.blobs() == [b"ab", b"", b"cde"]
    assert Payloads.from_lists([], []).blobs() == []
