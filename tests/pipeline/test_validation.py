"""edopipe.pipeline.runner: a pipeline file is checked whole before any stage runs (issue 16)."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from edopipe.errors import ConfigError, UsageError
from edopipe.pipeline.file import load_pipeline
from edopipe.pipeline.runner import run
from edopipe.pipeline.spec import registered
from edopipe.store.layout import clear_partials
from tests.pipeline.test_runner import CALLS, gen, toml


@pytest.fixture
def toy() -> Iterator[list[str]]:
    """The dummy first stage gen, registered for the test; the list of the stages that ran."""
    CALLS.clear()
    with registered("gen", gen, "1", consumes=(), produces="raw"):
        yield CALLS


def test_a_name_that_is_a_path_is_refused(toy: list[str], tmp_path: Path) -> None:
    for name in ("../../../x", str(tmp_path / "abs" / "x"), "a/b", "x\n"):
        p = toml(tmp_path / "p.toml", [("gen", {})], name=name.replace("\n", "\\n"))
        with pytest.raises(
            ConfigError, match=r"p\.toml, \[pipeline\]: the pipeline name .* is not allowed"
        ):
            run(p)
    assert toy == [] and not (tmp_path / "x.json").exists()
    assert not (tmp_path / "abs").exists()
    assert not list(tmp_path.parent.glob("x.json"))


def test_a_stage_id_that_is_a_path_is_refused(tmp_path: Path) -> None:
    (tmp_path / "p.toml").write_text('[[stages]]\nstage = "gen"\nid = "../up"\n')
    with pytest.raises(ConfigError, match=r"stage 1: the stage id '\.\./up' is not allowed"):
        load_pipeline(tmp_path / "p.toml")


def test_a_typo_in_a_later_stage_stops_the_run_before_the_first(
    toy: list[str], tmp_path: Path
) -> None:
    stages = [("gen", {}), ("train", {"epochs": 1, "bacth_size": 4})]
    with pytest.raises(
        ConfigError,
        match=r"p\.toml, stage 2 \('train'\): stage 'train' has no parameter\(s\) 'bacth_size'; "
        r"it takes .*batch_size.* Did you mean 'batch_size'\? Fix \[stages\.params\]\.",
    ):
        run(toml(tmp_path / "p.toml", stages))
    assert toy == []


def test_a_bad_delta_scale_stops_the_run_before_the_first_stage(
    toy: list[str], tmp_path: Path
) -> None:
    stages = [("gen", {}), ("export", {"delta_scale": "per_axis"})]
    with pytest.raises(
        ConfigError,
        match=r"p\.toml, stage 2 \('export'\): the delta_scale 'per_axis' is not one of "
        r"isotropic, per-axis\. Did you mean 'per-axis'\? Use one of them\.",
    ):
        run(toml(tmp_path / "p.toml", stages))
    assert toy == []


def runs_file(tmp_path: Path, runs: str) -> Path:
    path = tmp_path / "r.toml"
    path.write_text(
        '[pipeline]\nstore = "store"\n[[stages]]\nstage = "gen"\n'
        f'[[stages]]\nstage = "train"\n[stages.params]\nepochs = 1\nruns = [{runs}]\n'
    )
    return path


@pytest.mark.parametrize(
    ("runs", "message"),
    [
        (
            '{ variant = "EDO", env = "bandage" }, { varaint = "NC", env = "lift" }',
            r"stage 2 \('train'\): The train stage's run 2: unknown run key\(s\) 'varaint'; the "
            r"valid keys are .* Did you mean 'variant'\?",
        ),
        (
            '{ env = "bandage", name = "x" }',
            r"The train stage's run 1 \(x\) has no `variant`; give every run a variant",
        ),
        (
            '{ variant = "EDOO", env = "bandage" }',
            r"run 1: the model variant 'EDOO' is not one of EDO, EDO-Net, NC, EDO1, OF, OS, OI\. "
            "Did you mean",
        ),
        (
            '{ variant = "EDO", env = "bandge" }',
            r"run 1: the env 'bandge' is not one of bandage, lift\. Did you mean 'bandage'\?",
        ),
        (
            '{ variant = "EDO", env = "lift", schedule = "cosin" }',
            r"the schedule 'cosin' is not one of constant, cosine, onecycle\. Did you mean "
            r"'cosine'\?",
        ),
        (
            '{ variant = "EDO", env = "lift", name = "../out" }',
            r"run 1: the run name '\.\./out' is not allowed",
        ),
        (
            '{ variant = "EDO", env = "lift", init_from = "later" }',
            r"Run edo-lift starts from 'later', which is not an earlier run",
        ),
    ],
)
def test_every_runs_entry_is_checked_before_anything_trains(
    toy: list[str], tmp_path: Path, runs: str, message: str
) -> None:
    with pytest.raises(ConfigError, match=message):
        run(runs_file(tmp_path, runs))
    assert toy == []  # gen did not run


@pytest.mark.parametrize(
    ("stage", "params", "message"),
    [
        ("simulate", {"envs": ["pull", "lfit"]}, r"the environment 'lfit' .* Did you mean 'lift'"),
        ("simulate", {"executor": "proces"}, r"the executor 'proces' .* Did you mean 'process'"),
        ("extract-graphs", {"rowz": 8}, r"no parameter\(s\) 'rowz'.* Did you mean 'rows'"),
        ("evaluate", {"probe_epoch": 3}, r"Did you mean 'probe_epochs'"),
        ("split", {"sead": 1}, r"Did you mean 'seed'"),
    ],
)
def test_builtin_stage_parameters_are_checked_up_front(
    tmp_path: Path, stage: str, params: dict[str, object], message: str
) -> None:
    with pytest.raises(ConfigError, match=message):
        run(toml(tmp_path / "p.toml", [(stage, params)]))


def test_a_wrong_stage_name_is_a_usage_error_with_a_suggestion(tmp_path: Path) -> None:
    with pytest.raises(
        UsageError,
        match=r"'smooth-force', which is not a registered stage.*"
        r"Did you mean 'smooth-forces'\?",
    ) as info:
        run(toml(tmp_path / "p.toml", [("smooth-force", {})]))
    assert info.value.exit_code == 2


def test_only_partials_of_dead_owners_are_cleared(tmp_path: Path) -> None:
    gone = subprocess.Popen(["true"])
    gone.wait()
    stage = tmp_path / "total"
    stage.mkdir(parents=True)
    live = stage / f".abc.partial-{os.getppid()}"  # a running process: still writing it
    mine = stage / f".abc.partial-{os.getpid()}"
    dead_dir = stage / f".abc.partial-{gone.pid}"
    old = stage / f".abc.old-{gone.pid}"
    for d in (live, mine, dead_dir, old):
        d.mkdir()
    cleared = clear_partials(tmp_path)
    assert sorted(cleared) == sorted([f"total/{dead_dir.name}", f"total/{old.name}"])
    assert live.is_dir() and mine.is_dir() and not dead_dir.exists() and not old.exists()


@pytest.mark.parametrize(
    ("stage", "params", "message"),
    [
        ("extract-graphs", "camera = { dropuot = 0.1 }", r"'dropuot'.*Did you mean 'dropout'"),
        ("extract-graphs", "camera = { dropout = -0.1 }", r"camera\.dropout must be a non-neg"),
        ("extract-graphs", 'graph_source = "mseh"', r"graph source 'mseh'.*Did you mean 'mesh'"),
        ("extract-graphs", 'sensor_model = "rgi"', r"sensor model 'rgi'.*Did you mean 'rig'"),
        ("smooth-forces", "force_noise = { noise_force_z = nan }", r"force_noise\.noise_force_z"),
        ("smooth-forces", "seed = -2", r"sensor seed must be a non-negative integer, not -2"),
    ],
)
def test_a_bad_sensor_parameter_stops_the_run_naming_the_file_and_key(
    tmp_path: Path, stage: str, params: str, message: str
) -> None:
    p = tmp_path / "p.toml"
    p.write_text(
        f'[pipeline]\nname = "s"\nstore = "store"\n\n[[stages]]\nstage = "{stage}"\n'
        f"[stages.params]\n{params}\n"
    )
    with pytest.raises(UsageError, match=message) as info:
        run(p)
    assert str(info.value).startswith(str(p)) and info.value.exit_code == 2
    assert not (tmp_path / "store").exists()
