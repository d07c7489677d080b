"""Each stage's parameters are declared once (a typed record or its library function's
keywords): the keys the stage's check accepts, the parameters its spec declares and the options
of the command of the same name agree, defaults included."""

from __future__ import annotations

import enum
import inspect
from typing import Any

import pytest
import typer

from edopipe.cli.app import app
from edopipe.errors import ConfigError
from edopipe.pipeline.spec import (
    NO_DEFAULT,
    STAGES,
    StageSpec,
    check_choices,
    enum_values,
    keyword_params,
)
from edopipe.pipeline.stages import register_builtin

# The option of the command that sets a stage key, where the names (or what they take) differ;
# their defaults are not compared.
ALIAS = {
    "simulate": {"envs": "env"},
    "ingest": {
        "wrench_topics": "wrench_topic",
        "sensor": "sensor_key",
        "action": "action_topic",
        "manifest": "manifest",  # a file in the recordings folder; on the command line, any path
    },
    "extract-graphs": {
        "seed": "sensor_seed",
        "gripper_a_frame": "gripper_frames",
        "gripper_b_frame": "gripper_frames",
    },
    "smooth-forces": {"seed": "sensor_seed", "rate_hz": "rate"},
    "train": {"envs": "env", "variants": "variant", "seeds": "seed", "T_max": "t_max"},
}
# The keys only a pipeline sets, with the reason the command lacks them.
PIPELINE_ONLY = {
    "ingest": {"workers"},  # ingest reads its recordings one by one
    "extract-graphs": {"camera"},  # a table overriding the camera's figures by name
    "smooth-forces": {"force_noise"},  # a table overriding the F/T noise figures by name
    "train": {"runs", "executor", "workers"},  # the stage's list of runs and how it runs them
}


def _spec(stage: str) -> StageSpec:
    register_builtin()
    return STAGES[stage]


def _options(command: str) -> dict[str, Any]:
    group = typer.main.get_command(app)
    return {p.name: p for p in group.commands[command].params}  # type: ignore[attr-defined]


BUILTIN = ["simulate", "ingest", "extract-graphs", "smooth-forces", "split", "export", "train"]
BUILTIN += ["evaluate"]


@pytest.mark.parametrize("stage", BUILTIN)
def test_the_check_refuses_a_typo_listing_exactly_the_declared_keys(stage: str) -> None:
    spec = _spec(stage)
    keys = sorted(spec.accepted() - {"overwrite"})
    assert spec.check is not None
    typo = keys[0] + "x"
    with pytest.raises(ConfigError, match=rf"Did you mean '{keys[0]}'\?") as err:
        spec.check({typo: 1}, "p.toml, stage 1")
    listed = str(err.value).split("it takes ", 1)[1].split(".", 1)[0].split(", ")
    assert listed == keys


@pytest.mark.parametrize("stage", BUILTIN)
def test_every_key_of_a_stage_is_an_option_of_its_command_with_the_same_default(
    stage: str,
) -> None:
    options = _options(stage)
    defaults = {p.name: p.default for p in _spec(stage).declared()}
    alias = ALIAS.get(stage, {})
    for key in sorted(_spec(stage).accepted() - PIPELINE_ONLY.get(stage, set())):
        name = alias.get(key, key.lower())
        assert name in options, f"{stage}: no option for the key {key!r}"
        if key in alias or key not in defaults:
            continue
        given, declared = options[name].default, defaults[key]
        if isinstance(declared, tuple | list) and isinstance(given, str):
            given = tuple(x for x in given.split(","))
            declared = tuple(map(str, declared))
        if declared is None or declared is NO_DEFAULT or callable(declared):
            continue
        assert given == declared, f"{stage}: --{name} defaults to {given!r}, not {declared!r}"


def test_the_pipeline_only_keys_are_keys() -> None:
    for stage, keys in PIPELINE_ONLY.items():
        assert keys <= _spec(stage).accepted(), stage
        assert not keys & {p for p in _options(stage)}, stage


def test_the_declared_defaults_are_those_of_the_records_and_functions() -> None:
    from edopipe import datasets
    from edopipe.evaluate.params import EvaluateParams
    from edopipe.train.params import TrainParams

    declared = {p.name: p.default for p in _spec("export").declared()}
    assert (
        declared["shard_rows"]
        == inspect.signature(datasets.export).parameters["shard_rows"].default
    )
    assert {p.name: p.default for p in _spec("evaluate").declared()} == {
        "split": EvaluateParams.split,
        "probe_epochs": EvaluateParams.probe_epochs,
        "seed": EvaluateParams.seed,
        "probe_T": EvaluateParams.probe_T,
    }
    train = {p.name: p.default for p in _spec("train").declared()}
    assert train["epochs"] == TrainParams.epochs and train["runs"] is NO_DEFAULT


class Shade(enum.StrEnum):
    LIGHT = "light"
    DARK = "dark"


def _painted(*, shade: Shade | str = "light", coats: int = 2, name: str = "") -> None:
    """A library function with one closed-set keyword."""


def test_a_keyword_annotated_with_an_enum_declares_its_values_and_is_checked() -> None:
    declared = {p.name: p for p in keyword_params(_painted)}
    assert declared["shade"].choices == ("light", "dark")
    assert declared["coats"].choices == () and declared["name"].choices == ()
    assert enum_values(Shade) == ("light", "dark") and enum_values(int | None) == ()
    check_choices({"shade": "dark", "coats": 3}, declared.values(), "p.toml, stage 1")
    with pytest.raises(
        ConfigError,
        match=r"^p\.toml, stage 1: the shade 'drak' is not one of light, dark\. "
        r"Did you mean 'dark'\? Use one of them\.$",
    ):
        check_choices({"shade": "drak"}, declared.values(), "p.toml, stage 1")
    with pytest.raises(ConfigError, match="the shade 3 is not one of light, dark"):
        check_choices({"shade": 3}, declared.values(), "p.toml, stage 1")


def test_the_export_stage_checks_every_closed_set_it_declares() -> None:
    from edopipe.datasets import export

    closed = {p.name: p.choices for p in keyword_params(export) if p.choices}
    assert closed == {"delta_scale": ("isotropic", "per-axis")}
