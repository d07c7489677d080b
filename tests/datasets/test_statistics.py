"""Normalisation statistics: per environment, floored channels, and constant parameters."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from edopipe.datasets import export, read_card, shards, split
from edopipe.datasets import torchdata as data
from edopipe.datasets.card import ENVIRONMENTS
from edopipe.datasets.export_build import _isotropic, _scales
from edopipe.errors import UsageError
from edopipe.train.device import param_statistics

from .fixtures import param_grid, write_processed


def _export(tmp_path: Path, n: int = 10, **kwargs: Any) -> Path:
    eps = tmp_path / "eps"
    eps.mkdir()
    for i, (k, b) in enumerate(param_grid(143)[(i * 37) % 143] for i in range(n)):
        for env in ("pull", "lift", "bandage"):
            # mass is the same for every cloth: it must not reach the models
            physical = {"elastic_stiffness": k, "bending_stiffness": b, "mass": 0.03}
            write_processed(
                eps, f"s{i:03d}", env, stiffness=k, bending=b, physical=physical, seed=i
            )
    split([eps], tmp_path / "split.json", seed=0)
    export([eps], tmp_path / "split.json", tmp_path / "ds", **kwargs)
    return tmp_path / "ds"


def test_noise_channels_are_centred_not_scaled(tmp_path: Path) -> None:
    ds = _export(tmp_path)
    card = read_card(ds)
    force = card.statistics["by_environment"]["bandage"]["force"]
    # The fixture's fy is exactly 0 and its torques are 1e-3 noise beside forces of tens of N.
    layout = card.data["force_layout"]
    fy = [j for j, name in enumerate(layout) if name.endswith(".fy")]
    assert all(force["floored"][j] and force["scale"][j] == 1.0 for j in fy)
    fz = [j for j, name in enumerate(layout) if name.endswith(".fz")]
    assert not any(force["floored"][j] for j in fz)
    assert [force["scale"][j] for j in fz] == [force["std"][j] for j in fz]
    # what the datasets divide by is the scale
    st = shards.statistics(ds)
    assert torch.equal(st["force/bandage"][1], torch.tensor(force["scale"], dtype=torch.float32))


def test_scales_floor_noise_relative_to_group_and_statistic() -> None:
    scale, floored = _scales([1.0, 2e-5, 0.5, 1e-3, 1e-9, 2e-3], 3)
    assert floored == [False, True, False, False, True, False]
    assert scale == [1.0, 1.0, 0.5, 1e-3, 1.0, 2e-3]
    # a whole group of numerical noise next to real channels is floored by the statistic's std
    _, floored = _scales([2.0, 1.0, 3.0, 1e-7, 3e-7, 2e-7], 3)
    assert floored == [False, False, False, True, True, True]
    assert _scales([0.0, 0.0, 0.0], 3)[1] == [True, True, True]


def test_constant_parameters_are_left_to_the_card(tmp_path: Path) -> None:
    ds = _export(tmp_path)
    card = read_card(ds)
    assert card.data["param_names"] == ["bending_stiffness", "elastic_stiffness", "mass"]
    assert card.data["model_param_names"] == ["bending_stiffness", "elastic_stiffness"]
    assert card.statistics["params"]["constant"] == [False, False, True]
    assert shards.model_param_names(card) == ("bending_stiffness", "elastic_stiffness")
    t = data.load_split(ds, "train")
    assert t.params.shape[1] == 2
    mean, std = param_statistics(card)
    assert mean.shape == std.shape == (2,)
    assert np.isclose(float(std[1]), card.statistics["params"]["std"][1])


def test_delta_has_one_scale_for_its_three_axes_by_default(tmp_path: Path) -> None:
    ds = _export(tmp_path)
    card = read_card(ds)
    assert card.data["params"]["delta_scale"] == "isotropic"
    for stat in (card.statistics["delta"], card.statistics["by_environment"]["lift"]["delta"]):
        root_mean_var = float(np.sqrt(np.mean(np.square(stat["std"]))))
        assert stat["scale"] == pytest.approx([root_mean_var] * 3)
        assert stat["floored"] == [False] * 3
    # the datasets divide every axis of δG by that one scale
    t = data.load_split(ds, "train", normalised=False)
    n = data.load_split(ds, "train", normalised=True)
    lift = t.env == ENVIRONMENTS.index("lift")
    mean = torch.tensor(card.statistics["by_environment"]["lift"]["delta"]["mean"])
    s = card.statistics["by_environment"]["lift"]["delta"]["scale"][0]
    assert torch.allclose(n.delta[lift], (t.delta[lift] - mean) / s, atol=1e-5)


def test_delta_per_axis_scales_each_axis_by_its_std(tmp_path: Path) -> None:
    ds = _export(tmp_path, delta_scale="per-axis")
    card = read_card(ds)
    stat = card.statistics["by_environment"]["bandage"]["delta"]
    assert card.data["params"]["delta_scale"] == "per-axis"
    assert [s for s, f in zip(stat["scale"], stat["floored"], strict=True) if not f] == [
        s for s, f in zip(stat["std"], stat["floored"], strict=True) if not f
    ]
    # a different scale is a different dataset
    (tmp_path / "iso").mkdir()
    iso = _export(tmp_path / "iso")
    assert read_card(iso).version_id != card.version_id


def test_isotropic_scale_floors_only_a_displacement_that_never_moves() -> None:
    still = {"mean": [0.0] * 3, "std": [0.0] * 3, "scale": [1.0] * 3, "floored": [True] * 3,
             "count": 4}  # fmt: skip
    assert _isotropic(still)["floored"] == [True] * 3
    moving = {**still, "std": [0.0, 3.0, 4.0]}
    assert _isotropic(moving)["scale"] == pytest.approx([np.sqrt(25 / 3)] * 3)
    assert _isotropic(moving)["floored"] == [False] * 3


def test_a_bad_delta_scale_is_a_usage_error_naming_it(tmp_path: Path) -> None:
    with pytest.raises(
        UsageError, match=r"delta_scale 'isotropc' is not one of isotropic, per-axis"
    ):
        _export(tmp_path, delta_scale="isotropc")
