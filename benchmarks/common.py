"""Shared helpers for the benchmarks: timing and the result table."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Row:
    """One measured comparison: ours against a reference, both in ``unit`` (higher is better
    unless ``lower_is_better``)."""

    name: str
    ours: float
    reference: float
    unit: str
    target: str = ""
    lower_is_better: bool = False
    note: str = ""

    @property
    def ratio(self) -> float:
        """ours / reference."""
        return self.ours / self.reference if self.reference else float("nan")


def best_of(fn: Callable[[], object], repeat: int = 5, number: int = 1) -> float:
    """Best wall time in seconds of ``number`` calls of ``fn``, over ``repeat`` rounds."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def interleaved(
    ours: Callable[[], object], reference: Callable[[], object], repeat: int = 5
) -> tuple[float, float]:
    """Best times of two functions run alternately, so machine noise hits both alike."""
    a, b = interleaved_all([ours, reference], repeat)
    return a, b


def interleaved_all(
    fns: list[Callable[[], object]],
    repeat: int = 5,
    setup: list[Callable[[], object] | None] | None = None,
) -> list[float]:
    """Best times of several functions run in turn, ``repeat`` rounds.

    ``setup[i]``, when given, runs untimed before each call of ``fns[i]`` (clearing the
    previous call's output, say).
    """
    best = [float("inf")] * len(fns)
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            prepare = setup[i] if setup else None
            if prepare is not None:
                prepare()
            t0 = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - t0)
    return best
