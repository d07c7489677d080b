"""The ridge probe of benchmarks/observation_probe.py: it recovers a linear relation, finds
nothing in noise, and its two solves (features above or below the rows) agree."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from benchmarks.common import BENCH_README
from benchmarks.observation_probe import _ridge_fit, _ridge_predict, leave_one_out, ridge_probe


def _data(n: int, d: int, seed: int, signal: bool) -> tuple[np.ndarray, np.ndarray]:
    """Features as the observed graphs are: many noisy readings of two latent properties."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 2))
    x = u @ rng.normal(size=(2, d)) + 0.5 * rng.normal(size=(n, d))
    y = u if signal else rng.normal(size=(n, 2))
    return x, y


@pytest.mark.parametrize("d", [8, 400])
def test_a_linear_relation_is_recovered_on_unseen_rows(d: int) -> None:
    x, y = _data(200, d, 0, signal=True)
    mse, per, alpha = ridge_probe(x[:120], y[:120], x[120:], y[120:])
    assert per.shape == (2,)
    assert mse < 0.1 * float(y[120:].var(0).mean()), (mse, alpha)


def test_noise_is_not_fitted_on_unseen_rows() -> None:
    x, y = _data(200, 400, 1, signal=False)
    mse, _, alpha = ridge_probe(x[:120], y[:120], x[120:], y[120:])
    # the best a probe can do on noise is the mean; the chosen penalty keeps it near that
    assert mse > 0.8 * float(((y[120:] - y[:120].mean(0)) ** 2).mean()), alpha
    assert alpha >= 10.0


@settings(max_examples=20, deadline=None)
@given(
    n=st.integers(6, 30), d=st.integers(1, 40), alpha=st.floats(1e-2, 1e3), seed=st.integers(0, 99)
)
def test_the_kernel_and_primal_solves_agree(n: int, d: int, alpha: float, seed: int) -> None:
    x, y = _data(n, d, seed, signal=True)
    fit = _ridge_fit(x, y, alpha)
    mu, sd, _, y_mean = fit
    xs = (x - mu) / sd
    primal = np.linalg.solve(xs.T @ xs + alpha * np.eye(d), xs.T @ (y - y_mean))
    np.testing.assert_allclose(_ridge_predict(fit, x), xs @ primal + y_mean, rtol=1e-6, atol=1e-8)


def test_leave_one_out_reads_what_each_output_carries() -> None:
    # the first output is carried by the features, the second is noise: the per-output MSE
    # says which, and the mean's MSE is the baseline each is compared with
    x, y = _data(40, 30, 2, signal=True)
    y[:, 1] = np.random.default_rng(3).normal(size=40)
    probe, base = leave_one_out(x, y)
    assert probe.shape == base.shape == (2,)
    assert probe[0] < 0.2 * base[0], (probe, base)
    assert probe[1] > 0.8 * base[1], (probe, base)
    # the baseline is each row against the mean of the others
    rest_means = np.array([np.delete(y, i, 0).mean(0) for i in range(40)])
    np.testing.assert_allclose(base, ((rest_means - y) ** 2).mean(0))


def test_every_table_block_is_in_the_benchmarks_readme() -> None:
    text = BENCH_README.read_text(encoding="utf-8")
    for label in (
        "sim-paper",
        "sim-paper-split1",
        "sim-paper-subset",
        "real-bandage",
        "real-bandage-loo",
    ):
        assert text.count(f"<!-- probe:{label} -->") == 1, label
        assert text.count(f"<!-- /probe:{label} -->") == 1, label


def test_the_observation_rows_of_an_export(sim_export: Path) -> None:
    from benchmarks.observation_probe import observation_rows, table
    from edopipe.datasets.card import read_card
    from edopipe.datasets.shards import model_param_names

    rows = observation_rows(sim_export, "val", ["first", "even"], per_parameter=True)
    names = list(model_param_names(read_card(sim_export)))
    assert names
    expected = {
        f"observed graphs, {rule}{part}"
        for rule in ("first", "even")
        for part in ("", *(f": {n} alone" for n in names))
    }
    assert expected | {"the train cloths' mean"} <= set(rows)
    # the mean over parameters is the mean of the per-parameter rows
    for rule in ("first", "even"):
        for t, v in rows[f"observed graphs, {rule}"].items():
            per = [rows[f"observed graphs, {rule}: {n} alone"][t] for n in names]
            assert v == pytest.approx(sum(per) / len(per))
    # at T = 1 both rules read the cloth at rest
    assert rows["observed graphs, first"][1] == rows["observed graphs, even"][1]
    loo = observation_rows(sim_export, "loo", ["first"])
    assert set(loo) == {"observed graphs", "the train cloths' mean"}
    assert all(np.isfinite(v) for d in loo.values() for v in d.values())
    text = table("x", sim_export, "loo", loo, {})
    assert "each train and val cloth left out in turn" in text
