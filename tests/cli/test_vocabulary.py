"""One vocabulary across commands: --env, --observations (-T), the paper's model names, and
no environment guessed for a recording."""

from __future__ import annotations

from pathlib import Path

import pytest

from edopipe.cli.app import main
from edopipe.errors import ConfigError
from edopipe.model.config import Variant
from edopipe.pipeline.stages.train import check_train


def test_the_paper_s_model_names_are_accepted_wherever_a_variant_is() -> None:
    assert Variant.parse("EDO-Net") is Variant.parse("edo") is Variant.EDO
    assert Variant.parse("edo1") is Variant.EDO1 and Variant.parse("oi") is Variant.OI
    check_train({"variants": ["EDO-Net", "NC"], "envs": ["lift"]}, "p.toml, stage 6")
    check_train({"runs": [{"variant": "edo-net", "env": "bandage"}]}, "p.toml, stage 6")
    with pytest.raises(ConfigError, match=r"run 1: the model variant 'EDO-Nte' .* Did you mean"):
        check_train({"runs": [{"variant": "EDO-Nte", "env": "bandage"}]}, "p.toml, stage 6")


def test_a_recording_s_environment_is_never_guessed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "rec").mkdir()
    rc = main(["ingest", str(tmp_path / "rec"), "--sample-id", "t01", "--out", str(tmp_path / "o")])
    assert rc == 2
    assert "--sample-id needs --env (pull, lift or bandage)" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    ("command", "flags"),
    [
        ("ingest", ["--env"]),
        ("simulate", ["--env"]),
        ("train", ["--env", "--observations", "-T"]),
    ],
)
def test_the_same_flag_names_the_same_thing(
    command: str, flags: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([command, "--help"]) == 0
    text = capsys.readouterr().out
    for flag in flags:
        assert f"{flag} " in text or f"{flag}," in text, (command, flag)
    assert "--environment" not in text and "--T " not in text
