"""The sensor model: presets, checked figures, seeded draws and the force noise's statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edopipe.core.series import WrenchSeries
from edopipe.errors import UsageError
from edopipe.sim.sensors import (
    D435,
    HEX_E,
    DepthCamera,
    ForceNoise,
    Preset,
    add_force_noise,
    sensor_model,
    stream_rng,
)


def _still(n: int = 20_000, force: float = 1.5) -> WrenchSeries:
    """A sensor at rest holding a constant load, 1 kHz."""
    t = np.arange(n, dtype=np.int64) * 1_000_000
    f = np.tile([force, -force, 2 * force], (n, 1))
    return WrenchSeries("a", "ft_a", t, f, np.zeros((n, 3)))


def test_presets_are_exact_and_the_rig() -> None:
    none = sensor_model("none")
    assert none.preset is Preset.NONE and none.force.exact
    cam = none.camera
    assert cam.depth_noise_at_1m == cam.dropout == cam.edge_dropout == cam.baseline == 0
    rig = sensor_model(Preset.RIG)
    assert rig.force == HEX_E and rig.camera == D435
    # The figures of the module doc: HEX-E signal noise and resolution, a D435 at 848 x 480.
    assert HEX_E.noise.tolist() == [0.035, 0.035, 0.15, 0.002, 0.002, 0.001]
    assert HEX_E.bias.tolist() == [0.2, 0.2, 0.8, 0.01, 0.01, 0.002]
    assert (D435.width, D435.height, D435.hfov_deg) == (848, 480, 90.0)
    assert D435.focal == pytest.approx(424.0)
    assert D435.depth_noise_at_1m == pytest.approx(0.08 / (424 * 0.05))
    assert float(D435.depth_sigma(np.array([0.77]))[0]) == pytest.approx(0.0022, abs=1e-4)
    tilt = math.degrees(math.atan2(math.hypot(*D435.offset[:2]), D435.offset[2]))
    assert 35 <= tilt <= 37


def test_fields_are_overridden_by_name() -> None:
    m = sensor_model("rig", camera={"dropout": 0.05, "offset": [0.0, -0.5, 0.5]})
    assert m.camera.dropout == 0.05 and m.camera.offset == (0.0, -0.5, 0.5)
    assert m.camera.depth_noise_at_1m == D435.depth_noise_at_1m  # the rest stays the rig's
    f = sensor_model("none", force_noise={"noise_force_z": 0.3})
    assert f.force.noise.tolist() == [0, 0, 0.3, 0, 0, 0] and not f.force.exact
    assert m.to_json()["camera"]["offset"] == [0.0, -0.5, 0.5]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"camera": {"dropuot": 0.1}}, r"camera parameter 'dropuot'.*Did you mean 'dropout'"),
        ({"force_noise": {"noise_z": 1.0}}, r"force_noise parameter 'noise_z'"),
        ({"camera": {"dropout": -0.1}}, r"camera\.dropout must be a non-negative"),
        ({"camera": {"dropout": 1.5}}, r"camera\.dropout must be at most 1"),
        ({"camera": {"depth_noise_at_1m": math.nan}}, r"camera\.depth_noise_at_1m"),
        ({"force_noise": {"bias_force_z": -1}}, r"force_noise\.bias_force_z"),
        ({"force_noise": {"noise_torque_xy": "x"}}, r"force_noise\.noise_torque_xy must be a"),
        ({"force_noise": {"noise_torque_xy": True}}, r"force_noise\.noise_torque_xy must be a"),
        ({"camera": {"width": 10.5}}, r"camera\.width must be a whole number"),
        ({"camera": {"hfov_deg": 0}}, r"camera\.hfov_deg must be a positive"),
        ({"camera": {"offset": [1.0, 2.0]}}, r"camera\.offset must be three numbers"),
        ({"camera": {"offset": [0.0, math.inf, 1.0]}}, r"camera\.offset\[1\]"),
        ({"camera": {"offset": [0.0, 0.0, 0.01]}}, r"camera\.offset puts the camera within"),
        ({"camera": [("dropout", 0.1)]}, r"overrides camera must be a table"),
    ],
)
def test_a_bad_figure_is_a_usage_error_naming_it(kwargs: dict, message: str) -> None:
    with pytest.raises(UsageError, match=message):
        sensor_model("rig", **kwargs)


def test_an_unknown_preset_is_a_usage_error() -> None:
    with pytest.raises(UsageError, match=r"sensor model 'rgi' is not one of none, rig.*'rig'"):
        sensor_model("rgi")


@given(
    name=st.sampled_from([f.name for f in ForceNoise.__dataclass_fields__.values()]),
    value=st.one_of(
        st.floats(max_value=-1e-12, allow_nan=False, allow_infinity=True),
        st.just(math.nan),
        st.just(math.inf),
    ),
)
def test_any_negative_or_non_finite_force_figure_is_refused(name: str, value: float) -> None:
    with pytest.raises(UsageError, match=rf"force_noise\.{name}"):
        ForceNoise(**{name: value})


@given(
    name=st.sampled_from(["depth_noise_at_1m", "baseline", "dropout", "edge_jump", "edge_dropout"]),
    value=st.one_of(st.floats(max_value=-1e-12), st.just(math.nan)),
)
def test_any_negative_camera_figure_is_refused(name: str, value: float) -> None:
    with pytest.raises(UsageError, match=rf"camera\.{name}"):
        DepthCamera(**{name: value})


def test_streams_are_seeded_by_seed_sample_environment_and_stream() -> None:
    def draws(*key: object) -> np.ndarray:
        return stream_rng(*key).random(4)  # type: ignore[arg-type]

    base = draws(0, "k10-b1", "lift", "camera")
    assert np.array_equal(base, draws(0, "k10-b1", "lift", "camera"))
    for other in [
        (1, "k10-b1", "lift", "camera"),
        (0, "k10-b2", "lift", "camera"),
        (0, "k10-b1", "pull", "camera"),
        (0, "k10-b1", "lift", "force/a"),
    ]:
        assert not np.array_equal(base, draws(*other))
    with pytest.raises(UsageError, match="seed must be a non-negative integer"):
        stream_rng(-1, "k", "lift", "camera")


def test_force_noise_has_a_constant_bias_and_white_noise_of_the_figures() -> None:
    series = _still()
    read = add_force_noise(series, HEX_E, stream_rng(0, "k10-b1", "lift", "force/a"))
    err = np.hstack([read.force - series.force, read.torque - series.torque])
    assert np.array_equal(read.t_ns, series.t_ns) and read.frame_id == series.frame_id
    # White: the std matches the datasheet's signal noise within sampling error (n = 20000:
    # the relative standard error of a std is 1 / sqrt(2 n) = 0.5 %) and neighbours do not
    # correlate.
    np.testing.assert_allclose(err.std(axis=0), HEX_E.noise, rtol=0.03)
    for k in range(6):
        r = np.corrcoef(err[:-1, k], err[1:, k])[0, 1]
        assert abs(r) < 0.03
    # Constant within the recording: the mean of any stretch is the same bias.
    halves = err.reshape(2, -1, 6).mean(axis=1)
    np.testing.assert_allclose(halves[0], halves[1], atol=4 * HEX_E.noise.max() / 100)


def test_the_bias_varies_across_recordings_with_the_figures() -> None:
    series = _still(n=200)
    biases = np.array(
        [
            (add_force_noise(series, HEX_E, stream_rng(0, f"s{i}", "pull", "force/a")).force
             - series.force).mean(axis=0)
            for i in range(600)
        ]
    )  # fmt: skip
    # 600 recordings: the std of their biases is the resolution figure (a few % off), the mean
    # zero (within 3 standard errors); the noise of 200 samples adds 1 % of it at most.
    np.testing.assert_allclose(biases.std(axis=0), HEX_E.bias[:3], rtol=0.12)
    assert (np.abs(biases.mean(axis=0)) < 3 * HEX_E.bias[:3] / np.sqrt(600)).all()


def test_the_bias_does_not_depend_on_the_length() -> None:
    """The bias comes first and the noise row by row: a longer recording of the same stream
    starts with the same draws."""
    short, long = _still(n=10), _still(n=5000)
    a = add_force_noise(short, HEX_E, stream_rng(3, "s", "lift", "force/b"))
    b = add_force_noise(long, HEX_E, stream_rng(3, "s", "lift", "force/b"))
    assert np.array_equal(a.force - short.force, (b.force - long.force)[:10])


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32), n=st.integers(1, 300))
def test_exact_noise_changes_nothing_and_draws_are_reproducible(seed: int, n: int) -> None:
    series = _still(n=n)
    same = add_force_noise(series, ForceNoise(), stream_rng(seed, "s", "bandage", "force/a"))
    assert np.array_equal(same.force, series.force) and np.array_equal(same.torque, series.torque)
    x = add_force_noise(series, HEX_E, stream_rng(seed, "s", "bandage", "force/a"))
    y = add_force_noise(series, HEX_E, stream_rng(seed, "s", "bandage", "force/a"))
    assert x.force.tobytes() == y.force.tobytes() and x.torque.tobytes() == y.torque.tobytes()
