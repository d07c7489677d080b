"""Payloads and the vectorised record packing."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from edopipe.payloads import Payloads, interleave

messages = st.lists(st.binary(max_size=40), max_size=30)


@given(payloads=messages, width=st.integers(0, 5), data=st.data())
def test_interleave_equals_joining_headers_and_payloads(
    payloads: list[bytes], width: int, data: st.DataObject
) -> None:
    batch = Payloads.from_lists(list(range(len(payloads))), payloads)
    heads = np.arange(len(payloads) * width, dtype=np.uint8).reshape(len(payloads), width)
    order = data.draw(st.permutations(range(len(payloads))))
    starts = batch.offsets[:-1][list(order)] if payloads else batch.offsets[:0]
    lengths = batch.lengths[list(order)] if payloads else batch.lengths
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
