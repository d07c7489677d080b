"""The training hyperparameters are declared once (edopipe.train.params.TrainParams): the
keywords of train(), the train stage's keys and the options of `edopipe train` agree with it."""

from __future__ import annotations

import inspect

import pytest
import typer

from edopipe.cli.app import app
from edopipe.errors import ConfigError
from edopipe.pipeline.stages.train import _train_keys, check_train
from edopipe.train.loop import train
from edopipe.train.params import TRAIN_PARAMS, TrainParams, train_default


def test_every_hyperparameter_is_a_keyword_of_train_with_the_record_s_default() -> None:
    sig = inspect.signature(train)
    for name in TRAIN_PARAMS:
        p = sig.parameters[name]
        assert p.kind is inspect.Parameter.KEYWORD_ONLY, name
        if name == "epochs":  # a script says how long it trains
            assert p.default is inspect.Parameter.empty
        else:
            assert p.default == train_default(name), name


def test_the_train_stage_takes_exactly_the_hyperparameters_and_how_a_run_runs() -> None:
    assert _train_keys() == {*TRAIN_PARAMS, "device", "threads"}
    every = {name: train_default(name) for name in TRAIN_PARAMS}
    every.update(T=5, epochs=3, T_max=30)
    check_train({"variants": ["EDO"], "envs": ["bandage"], **every}, "p.toml, stage 6")
    with pytest.raises(ConfigError, match=r"'wieght_decay'.*Did you mean 'weight_decay'\?"):
        check_train({"variants": ["EDO"], "envs": ["bandage"], "wieght_decay": 0.1}, "p.toml")


def test_the_train_command_has_an_option_per_hyperparameter_with_its_default() -> None:
    command = typer.main.get_command(app).commands["train"]  # type: ignore[attr-defined]
    options = {p.name: p for p in command.params}
    for name in TRAIN_PARAMS:
        option = options[name.lower()]  # T -> --T, T_sampling -> --T-sampling
        assert option.default == train_default(name), name
        help_text = " ".join(str(option.help).split())
        field = next(f for f in TrainParams.__dataclass_fields__.values() if f.name == name)
        assert help_text == field.metadata["help"], name
