"""Force smoothing (Savitzky–Golay on a uniform grid) and the pairing of graphs with forces."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray
from scipy.signal import savgol_filter

from edopipe.core.series import WrenchSeries
from edopipe.errors import InputError, UsageError
from edopipe.preprocess.forces import (
    NonFiniteWrenchError,
    PairingError,
    ShortStreamError,
    WrenchError,
    pair,
    smooth,
)

WHERE = "sample 's001'"
MS = 1_000_000


def wrench(t_ns: NDArray[np.int64] | list[int], data: NDArray[np.float64]) -> WrenchSeries:
    return WrenchSeries("ft_a", "ft_a_link", np.asarray(t_ns, np.int64), data[:, :3], data[:, 3:])


def as6(s: WrenchSeries) -> NDArray[np.float64]:
    return np.concatenate([s.force, s.torque], axis=1)


def noisy(n: int, seed: int = 0) -> NDArray[np.float64]:
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(size=(n, 6)), axis=0)


# --------------------------------------------------------------------------------------------
# smooth


def test_matches_a_direct_savgol_call_on_a_regular_stream() -> None:
    t = 5_000_000_000 + np.arange(300, dtype=np.int64) * 4 * MS
    data = noisy(300)
    out = smooth(wrench(t, data), where=WHERE)
    assert (out.window, out.order, out.resampled, out.shrunk) == (21, 3, False, False)
    assert out.rate_hz == pytest.approx(250.0)
    np.testing.assert_array_equal(out.series.t_ns, t)
    expected = savgol_filter(data, 21, 3, axis=0)
    for k in range(6):  # per axis, against one call per axis
        np.testing.assert_allclose(as6(out.series)[:, k], savgol_filter(data[:, k], 21, 3))
    np.testing.assert_allclose(as6(out.series), expected, rtol=0, atol=1e-12)
    assert (out.series.sensor_id, out.series.frame_id) == ("ft_a", "ft_a_link")


def test_other_window_and_order() -> None:
    t = np.arange(100, dtype=np.int64) * MS
    data = noisy(100, 1)
    out = smooth(wrench(t, data), window=11, order=2)
    np.testing.assert_allclose(as6(out.series), savgol_filter(data, 11, 2, axis=0), atol=1e-12)


def test_small_jitter_keeps_the_stamps() -> None:
    rng = np.random.default_rng(2)
    t = np.arange(200, dtype=np.int64) * 10 * MS + rng.integers(-20_000, 20_000, 200)
    out = smooth(wrench(t, noisy(200)))
    assert not out.resampled
    np.testing.assert_array_equal(out.series.t_ns, t)


def test_irregular_stamps_are_resampled_linearly_at_the_median_rate() -> None:
    rng = np.random.default_rng(3)
    dt = rng.choice([8 * MS, 10 * MS, 10 * MS, 12 * MS], size=399)
    t = 1_000 * MS + np.concatenate([[0], np.cumsum(dt)])
    data = noisy(400, 3)
    out = smooth(wrench(t, data), where=WHERE)
    assert out.resampled and out.rate_hz == pytest.approx(100.0)
    grid = out.series.t_ns
    assert grid[0] == t[0] and grid[-1] <= t[-1] < grid[-1] + 10 * MS
    assert set(np.diff(grid).tolist()) == {10 * MS}
    resampled = np.stack([np.interp(grid, t, data[:, k]) for k in range(6)], axis=1)
    np.testing.assert_allclose(as6(out.series), savgol_filter(resampled, 21, 3, axis=0))
    assert out.parameters()["resampling"] == "linear"


def test_rate_is_a_parameter() -> None:
    t = np.arange(101, dtype=np.int64) * 10 * MS
    out = smooth(wrench(t, noisy(101)), rate_hz=300.0)
    assert out.resampled and out.rate_hz == 300.0 and len(out.series) == 301
    steps = set(np.diff(out.series.t_ns).tolist())
    assert steps <= {3_333_333, 3_333_334}


@settings(max_examples=60, deadline=None, database=None, derandomize=True)
@given(
    rate=st.floats(20.0, 2000.0),
    n=st.integers(21, 400),
    jitter=st.floats(0.0, 0.45),
    seed=st.integers(0, 2**16),
    t0=st.integers(0, 2**62),
)
def test_resampling_keeps_a_linear_signal_exact(
    rate: float, n: int, jitter: float, seed: int, t0: int
) -> None:
    rng = np.random.default_rng(seed)
    period = 1e9 / rate
    dt = np.maximum(1, np.rint(period * (1 + jitter * rng.uniform(-1, 1, n - 1))))
    t = t0 + np.concatenate([[0], np.cumsum(dt)]).astype(np.int64)
    slope, icpt = rng.normal(size=6), rng.normal(size=6)
    data = icpt + np.outer((t - t[0]) / 1e9, slope)
    out = smooth(wrench(t, data), short="shrink")
    grid = out.series.t_ns
    assert grid[0] == t[0] and grid[-1] <= t[-1]
    if not out.resampled:  # within the jitter: the stream's own stamps, filtered as they are
        assert np.abs(np.diff(t) - np.median(np.diff(t))).max() <= 0.01 * np.median(np.diff(t))
        np.testing.assert_array_equal(grid, t)
        np.testing.assert_allclose(as6(out.series), savgol_filter(data, out.window, 3, axis=0))
        return
    step = 1e9 / out.rate_hz
    assert np.abs(np.diff(grid) - step).max() <= 1.0  # uniform, up to ns rounding
    assert t[-1] - grid[-1] < step
    expected = icpt + np.outer((grid - t[0]) / 1e9, slope)
    np.testing.assert_allclose(as6(out.series), expected, rtol=1e-7, atol=1e-7)


def test_short_stream_is_an_error_by_default() -> None:
    t = np.arange(15, dtype=np.int64) * MS
    with pytest.raises(
        ShortStreamError,
        match=rf"^{WHERE}, sensor 'ft_a': the wrench stream has 15 samples, fewer than the "
        r"smoothing window of 21; use a smaller window, or choose the 'shrink' fallback\.$",
    ):
        smooth(wrench(t, noisy(15)), where=WHERE)


@pytest.mark.parametrize(("n", "used"), [(15, 15), (14, 13), (6, 5), (5, 5)])
def test_shrink_fallback_uses_the_largest_odd_window_that_fits(n: int, used: int) -> None:
    t = np.arange(n, dtype=np.int64) * MS
    data = noisy(n, n)
    out = smooth(wrench(t, data), short="shrink")
    assert out.shrunk and out.window == used and out.parameters()["window"] == used
    np.testing.assert_allclose(as6(out.series), savgol_filter(data, used, 3, axis=0))
    assert not np.allclose(as6(out.series), data)  # smoothed, not passed through


def test_shrink_fallback_still_fails_below_the_order() -> None:
    t = np.arange(4, dtype=np.int64) * MS
    with pytest.raises(
        ShortStreamError,
        match=r"has 4 samples, fewer than the smoothing window of 21; it needs at least 5 "
        r"samples for order 3\.",
    ):
        smooth(wrench(t, noisy(4)), short="shrink", where=WHERE)


def test_short_after_resampling_says_so() -> None:
    t = np.array([0, 1, 2, 3, 40, 41, 42, 43, 44, 45, 46, 47, 48, 49, 50], np.int64) * MS
    with pytest.raises(ShortStreamError, match=r"has \d+ samples after resampling, fewer"):
        smooth(wrench(t, noisy(15)), window=99)


def test_empty_stream() -> None:
    with pytest.raises(ShortStreamError, match=rf"^{WHERE}, sensor 'ft_a': .* empty"):
        smooth(wrench([], np.zeros((0, 6))), where=WHERE)


@pytest.mark.parametrize(("value", "shown"), [(np.nan, "nan"), (np.inf, "inf"), (-np.inf, "-inf")])
def test_non_finite_wrench_names_sample_and_time(value: float, shown: str) -> None:
    t = 7_000 * MS + np.arange(50, dtype=np.int64) * MS
    data = noisy(50)
    data[30, 4] = value
    data[31, 0] = value
    with pytest.raises(
        NonFiniteWrenchError,
        match=rf"^{WHERE}, sensor 'ft_a': the wrench holds {shown} \(torque y\) at "
        r"t = 7030000000 ns \(sample 30 of 50; 2 samples are affected\); repair or drop",
    ):
        smooth(wrench(t, data), where=WHERE)


def test_timestamps_must_increase() -> None:
    t = np.array([0, 1, 2, 2, 3], np.int64) * MS
    with pytest.raises(
        WrenchError, match=r"timestamps do not increase at t = 2000000 ns \(sample 3, after"
    ):
        smooth(wrench(t, noisy(5)), short="shrink")


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"window": 20}, r"window must be a positive odd number, not 20"),
        ({"window": -3}, r"window must be a positive odd number, not -3"),
        ({"order": 21}, r"order must be at least 0 and below the window 21, not 21"),
        ({"short": "none"}, r"policy must be 'error' or 'shrink', not 'none'"),
        ({"rate_hz": 0.0}, r"rate must be a positive number of Hz, not 0.0"),
    ],
)
def test_bad_parameters_are_usage_errors(kw: dict[str, object], match: str) -> None:
    t = np.arange(50, dtype=np.int64) * MS
    with pytest.raises(UsageError, match=match):
        smooth(wrench(t, noisy(50)), **kw)  # type: ignore[arg-type]


def test_parameters_are_json_ready() -> None:
    out = smooth(wrench(np.arange(40, dtype=np.int64) * MS, noisy(40)))
    params = json.loads(json.dumps(out.parameters()))
    assert params == {
        "filter": "savgol",
        "window": 21,
        "order": 3,
        "mode": "interp",
        "rate_hz": 1000.0,
        "resampled": False,
        "resampling": "none",
        "shrunk": False,
    }


# --------------------------------------------------------------------------------------------
# pair


def _linear(t: NDArray[np.int64]) -> WrenchSeries:
    x = (t - t[0]).astype(np.float64) / 1e9
    return wrench(t, np.stack([x * (k + 1) - k for k in range(6)], axis=1))


def test_pair_interpolates_at_the_graph_times() -> None:
    t = 10**18 + np.arange(0, 1000, 10, dtype=np.int64) * MS  # epoch-sized stamps
    series = _linear(t)
    graph_t = t[0] + np.array([0, 5, 13, 985, 990], np.int64) * MS
    got = pair(graph_t, series, tolerance_ns=5 * MS, where=WHERE)
    x = (graph_t - t[0]) / 1e9
    np.testing.assert_allclose(got, np.stack([x * (k + 1) - k for k in range(6)], axis=1))
    assert got.shape == (5, 6)


def test_pair_at_both_sides_of_the_tolerance() -> None:
    t = np.array([0, 10, 20, 40, 50], np.int64) * MS
    series = _linear(t)
    tol = 10 * MS
    inside = np.array([30 * MS, 25 * MS, 50 * MS, 0], np.int64)  # 30 ms is exactly 10 ms away
    assert pair(inside, series, tolerance_ns=tol, where=WHERE).shape == (4, 6)
    with pytest.raises(
        PairingError,
        match=rf"^{WHERE}, sensor 'ft_a': 1 of 2 graphs have no wrench sample within the pairing "
        r"tolerance of 9999999 ns \(9.999999 ms\): t = 30000000 ns \(10 ms from the nearest "
        r"wrench sample\)\. Check the force recording for dropouts or raise the tolerance\.$",
    ) as info:
        pair(np.array([30 * MS, 20 * MS]), series, tolerance_ns=tol - 1, where=WHERE)
    assert info.value.gaps == [(30 * MS, 10 * MS)]


def test_pair_outside_the_wrench_span_is_a_gap() -> None:
    t = np.array([100, 110, 120], np.int64) * MS
    series = _linear(t)
    with pytest.raises(
        PairingError,
        match=r"2 of 3 graphs .*: t = 99000000 ns \(1 ms from the nearest wrench sample, before "
        r"the first wrench sample at 100000000 ns\); t = 121000000 ns \(1 ms .*, after the last "
        r"wrench sample at 120000000 ns\)\.",
    ) as info:
        pair(np.array([99, 105, 121]) * MS, series, tolerance_ns=5 * MS, where=WHERE)
    assert [g[0] for g in info.value.gaps] == [99 * MS, 121 * MS]


def test_pair_lists_at_most_ten_gaps() -> None:
    series = _linear(np.array([0, 1000], np.int64) * MS)
    graph_t = np.arange(100, 900, 50, dtype=np.int64) * MS
    with pytest.raises(PairingError, match=r"16 of 16 graphs .*, and 6 more\. Check") as info:
        pair(graph_t, series, tolerance_ns=MS, where=WHERE)
    assert len(info.value.gaps) == 16


@settings(max_examples=50, deadline=None, database=None, derandomize=True)
@given(
    step_ms=st.integers(1, 50),
    n=st.integers(2, 60),
    tol_ms=st.integers(0, 30),
    q=st.lists(st.integers(-100, 3100), min_size=1, max_size=20),
)
def test_pair_accepts_exactly_the_times_within_tolerance(
    step_ms: int, n: int, tol_ms: int, q: list[int]
) -> None:
    t = np.arange(n, dtype=np.int64) * step_ms * MS
    graph_t = np.array(q, np.int64) * MS
    nearest = np.abs(graph_t[:, None] - t[None]).min(axis=1)
    ok = (nearest <= tol_ms * MS) & (graph_t >= t[0]) & (graph_t <= t[-1])
    series = _linear(t)
    if ok.all():
        got = pair(graph_t, series, tolerance_ns=tol_ms * MS, where=WHERE)
        np.testing.assert_allclose(got[:, 0], graph_t / 1e9, atol=1e-9)
    else:
        with pytest.raises(PairingError) as info:
            pair(graph_t, series, tolerance_ns=tol_ms * MS, where=WHERE)
        assert [g[0] for g in info.value.gaps] == graph_t[~ok].tolist()


def test_pair_errors() -> None:
    empty = wrench([], np.zeros((0, 6)))
    with pytest.raises(PairingError, match=rf"^{WHERE}, sensor 'ft_a': the wrench stream is empty"):
        pair([1, 2], empty, tolerance_ns=MS, where=WHERE)
    assert pair([], empty, tolerance_ns=MS, where=WHERE).shape == (0, 6)
    with pytest.raises(UsageError, match=r"tolerance must not be negative, not -1 ns"):
        pair([1], _linear(np.array([0, 5])), tolerance_ns=-1, where=WHERE)
    with pytest.raises(WrenchError, match=r"not strictly increasing; smooth the stream first"):
        pair([1], wrench([0, 5, 5], np.zeros((3, 6))), tolerance_ns=MS, where=WHERE)
    assert issubclass(PairingError, InputError) and issubclass(ShortStreamError, InputError)


def test_pair_with_a_smoothed_stream() -> None:
    t = np.arange(200, dtype=np.int64) * 5 * MS
    smoothed = smooth(_linear(t)).series
    got = pair(t[::10] + 2 * MS, smoothed, tolerance_ns=3 * MS, where=WHERE)
    np.testing.assert_allclose(got[:, 1], 2 * (t[::10] + 2 * MS) / 1e9 - 1, atol=1e-9)
