"""Force/torque smoothing (Savitzky–Golay, as in Section V-A of EDO-Net) and pairing with graphs.

:func:`smooth` filters each of the six axes of one sensor's wrench with
``scipy.signal.savgol_filter`` (window 21, polynomial order 3, ``mode="interp"``). The filter
assumes evenly spaced samples, so a stream whose sample intervals differ from their median by
more than ``jitter`` (a fraction of the median) is first resampled by linear interpolation onto
a uniform grid: from the first stamp, one sample per ``1 / rate_hz`` seconds (rounded to whole
nanoseconds), up to the last stamp. The default rate is the median sample rate of the stream.
A stream within the jitter keeps its own stamps. The result records the window, order and rate
it used.

:func:`pair` interpolates a (smoothed) wrench linearly at each graph timestamp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from edopipe.core.series import WrenchSeries
from edopipe.errors import InputError, UsageError

_AXES = ("force x", "force y", "force z", "torque x", "torque y", "torque z")
_MAX_LISTED = 10


class WrenchError(InputError):
    """A wrench stream that cannot be smoothed or paired."""


class NonFiniteWrenchError(WrenchError):
    """A wrench holding NaN or infinite values."""


class ShortStreamError(WrenchError):
    """A wrench stream with fewer samples than the filter window."""


class PairingError(WrenchError):
    """Graph timestamps with no wrench sample within the pairing tolerance; see ``gaps``."""

    def __init__(self, message: str, gaps: list[tuple[int, int | None]]) -> None:
        super().__init__(message)
        self.gaps = gaps


@dataclass(frozen=True, eq=False)
class SmoothedWrench:
    """A smoothed wrench and how it was smoothed (window and rate actually used)."""

    series: WrenchSeries
    window: int
    order: int
    rate_hz: float
    resampled: bool
    shrunk: bool

    def parameters(self) -> dict[str, Any]:
        """The smoothing parameters as a JSON-ready mapping, for the episode lineage."""
        return {
            "filter": "savgol",
            "window": self.window,
            "order": self.order,
            "mode": "interp",
            "rate_hz": self.rate_hz,
            "resampled": self.resampled,
            "resampling": "linear" if self.resampled else "none",
            "shrunk": self.shrunk,
        }


def smooth(
    series: WrenchSeries,
    *,
    window: int = 21,
    order: int = 3,
    rate_hz: float | None = None,
    jitter: float = 0.01,
    short: Literal["error", "shrink"] = "error",
    where: str = "the wrench stream",
) -> SmoothedWrench:
    """Savitzky–Golay-smooth every axis of ``series``, resampled to a uniform rate if needed.

    ``rate_hz`` forces resampling at that rate. A stream with fewer samples than ``window``
    raises :class:`ShortStreamError` unless ``short="shrink"``, which uses the largest odd
    window that fits and is larger than ``order`` (``shrunk`` is then set); a stream too short
    even for that still raises. NaN or infinite values raise :class:`NonFiniteWrenchError`.
    """
    from scipy.signal import savgol_filter

    if window < 1 or window % 2 == 0:
        raise UsageError(f"The smoothing window must be a positive odd number, not {window}.")
    if not 0 <= order < window:
        raise UsageError(
            f"The polynomial order must be at least 0 and below the window {window}, not {order}."
        )
    if short not in ("error", "shrink"):
        raise UsageError(f"The short-stream policy must be 'error' or 'shrink', not {short!r}.")
    if rate_hz is not None and not (math.isfinite(rate_hz) and rate_hz > 0):
        raise UsageError(f"The resampling rate must be a positive number of Hz, not {rate_hz}.")
    label = f"{where}, sensor {series.sensor_id!r}"
    t = series.t_ns
    data = np.concatenate([series.force, series.torque], axis=1)
    _check_finite(t, data, label)
    if len(t) == 0:
        raise ShortStreamError(f"{label}: the wrench stream is empty, so it cannot be smoothed.")
    dt = np.diff(t)
    if (dt <= 0).any():
        i = int(np.flatnonzero(dt <= 0)[0])
        raise WrenchError(
            f"{label}: the wrench timestamps do not increase at t = {int(t[i + 1])} ns "
            f"(sample {i + 1}, after t = {int(t[i])} ns); re-ingest the recording with sorted, "
            "unique timestamps."
        )
    resampled = False
    rate = float(rate_hz) if rate_hz is not None else 0.0
    if len(t) > 1:
        lo, hi = int(dt.min()), int(dt.max())
        median = float(lo) if lo == hi else float(np.median(dt))  # a clock-driven stream: exact
        rate = rate or 1e9 / median
        if rate_hz is not None or float(np.max(np.abs(dt - median))) > jitter * median:
            t, data = _resample(t, data, 1e9 / rate)
            resampled = True

    used, shrunk = window, False
    if len(t) < window:
        smallest = order + 1 if order % 2 == 0 else order + 2
        fits = len(t) if len(t) % 2 == 1 else len(t) - 1
        if short == "error" or fits < smallest:
            hint = (
                "use a smaller window, or choose the 'shrink' fallback"
                if short == "error"
                else f"it needs at least {smallest} samples for order {order}"
            )
            raise ShortStreamError(
                f"{label}: the wrench stream has {len(t)} samples"
                f"{' after resampling' if resampled else ''}, fewer than the smoothing window "
                f"of {window}; {hint}."
            )
        used, shrunk = fits, True
    try:
        out = savgol_filter(data, used, order, axis=0, mode="interp")
    except ValueError as err:
        raise WrenchError(f"{label}: the Savitzky–Golay filter failed ({err}).") from err
    smoothed = WrenchSeries(series.sensor_id, series.frame_id, t, out[:, :3], out[:, 3:])
    return SmoothedWrench(smoothed, used, order, rate, resampled, shrunk)


def pair(
    graph_t_ns: ArrayLike,
    series: WrenchSeries,
    *,
    tolerance_ns: int,
    where: str,
) -> NDArray[np.float64]:
    """Interpolate the wrench linearly at each graph time: (len(graph_t_ns), 6) force + torque.

    A graph time outside the span of the wrench stamps, or farther than ``tolerance_ns`` from
    the nearest wrench sample, is a gap: :class:`PairingError` lists the gaps.
    """
    if tolerance_ns < 0:
        raise UsageError(f"The pairing tolerance must not be negative, not {tolerance_ns} ns.")
    gt = np.asarray(graph_t_ns, np.int64).reshape(-1)
    st = series.t_ns
    label = f"{where}, sensor {series.sensor_id!r}"
    if len(st) == 0:
        if len(gt) == 0:
            return np.empty((0, 6), np.float64)
        raise PairingError(
            f"{label}: the wrench stream is empty, so none of the {len(gt)} graphs can be "
            "paired with a force; check the recording's force sensor.",
            [(int(x), None) for x in gt],
        )
    if (np.diff(st) <= 0).any():
        raise WrenchError(
            f"{label}: the wrench timestamps are not strictly increasing; smooth the stream "
            "first or re-ingest the recording."
        )
    i = np.clip(np.searchsorted(st, gt), 1, max(len(st) - 1, 1))
    prev = st[i - 1]
    nxt = st[np.minimum(i, len(st) - 1)]
    nearest = np.minimum(np.abs(gt - prev), np.abs(nxt - gt))
    outside = (gt < st[0]) | (gt > st[-1])
    bad = np.flatnonzero(outside | (nearest > tolerance_ns))
    if len(bad):
        gaps: list[tuple[int, int | None]] = [(int(gt[k]), int(nearest[k])) for k in bad]
        listed = []
        for k in bad[:_MAX_LISTED]:
            side = (
                f", before the first wrench sample at {int(st[0])} ns"
                if gt[k] < st[0]
                else f", after the last wrench sample at {int(st[-1])} ns"
                if gt[k] > st[-1]
                else ""
            )
            listed.append(
                f"t = {int(gt[k])} ns ({nearest[k] / 1e6:.9g} ms from the nearest wrench "
                f"sample{side})"
            )
        more = f", and {len(bad) - _MAX_LISTED} more" if len(bad) > _MAX_LISTED else ""
        raise PairingError(
            f"{label}: {len(bad)} of {len(gt)} graphs have no wrench sample within the pairing "
            f"tolerance of {tolerance_ns} ns ({tolerance_ns / 1e6:.9g} ms): {'; '.join(listed)}"
            f"{more}. Check the force recording for dropouts or raise the tolerance.",
            gaps,
        )
    data = np.concatenate([series.force, series.torque], axis=1)
    x = (st - st[0]).astype(np.float64)
    q = (gt - st[0]).astype(np.float64)
    return np.stack([np.interp(q, x, data[:, k]) for k in range(6)], axis=1)


def _check_finite(t: NDArray[np.int64], data: NDArray[np.float64], label: str) -> None:
    bad = ~np.isfinite(data)
    if bad.any():
        i, k = (int(v) for v in np.argwhere(bad)[0])
        n_bad = int(bad.any(axis=1).sum())
        raise NonFiniteWrenchError(
            f"{label}: the wrench holds {data[i, k]} ({_AXES[k]}) at t = {int(t[i])} ns "
            f"(sample {i} of {len(t)}; {n_bad} samples are affected); repair or drop those "
            "samples before smoothing."
        )


def _resample(
    t: NDArray[np.int64], data: NDArray[np.float64], period_ns: float
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Linear interpolation onto a uniform grid from t[0], one sample per ``period_ns``."""
    span = int(t[-1] - t[0])
    n = math.floor(span / period_ns * (1 + 1e-12)) + 1
    offsets = np.rint(np.arange(n) * period_ns).astype(np.int64)
    offsets = offsets[offsets <= span]
    x = (t - t[0]).astype(np.float64)
    q = offsets.astype(np.float64)
    out = np.stack([np.interp(q, x, data[:, k]) for k in range(data.shape[1])], axis=1)
    return t[0] + offsets, out
