"""Everyday mistakes on the command line: one sentence and an exit code, never a traceback."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from edopipe.cli.app import main
from tests.ingest.test_folder import make_folder


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    rc = main(list(argv))
    captured = capsys.readouterr()
    text = " ".join((captured.err + captured.out).split())  # rich wraps long lines
    assert "Traceback" not in text
    return rc, text


def test_a_wrong_environment_is_a_usage_error_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "x"
    rc, text = run(
        capsys, "ingest", str(tmp_path), "--out", str(out), "--sample-id", "t01",
        "--env", "bandge",
    )  # fmt: skip
    assert rc == 2
    assert (
        "error: --env: the environment 'bandge' is not one of pull, lift, bandage. "
        "Did you mean 'bandage'? Use one of them." in text
    )
    assert not out.exists()


def test_a_sample_id_with_a_trailing_newline_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "o"
    rc, text = run(
        capsys,
        "ingest",
        str(tmp_path),
        "--sample-id",
        "t01\n",
        "--env",
        "bandage",
        "--out",
        str(out),
    )
    assert rc == 1 and "The sample id (--sample-id) 't01\\n' is not allowed" in text
    assert not out.exists()


def test_an_output_folder_that_cannot_be_made(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, text = run(capsys, "samples", "real", "/proc/nope/set")
    assert rc == 1 and text.startswith("error: Cannot use /proc/nope")
    assert "give --out a folder you can write to" in text
    rec = make_folder(tmp_path / "rec", n=1)
    rc, text = run(
        capsys, "ingest", str(rec), "--sample-id", "t01", "--env", "bandage", "--out", "/proc/nope"
    )
    assert rc == 2 and "Cannot create the output folder /proc/nope" in text


@pytest.mark.parametrize("name", ["a[/]b.mcap", "trunc[red]file.mcap"])
def test_names_with_brackets_are_shown_as_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str
) -> None:
    rc, text = run(capsys, "info", str(tmp_path / name))
    assert rc == 1 and name in text


def test_help_and_messages_keep_their_square_brackets(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, text = run(capsys, "ingest", "--help")
    assert rc == 0 and "Gripper jaw width [m]." in text
    (tmp_path / "p.toml").write_text('stages = 1\nnmae = "x"\n')
    rc, text = run(capsys, "run", str(tmp_path / "p.toml"))
    assert rc == 2 and "Put stages in [[stages]] tables." in text and "[pipeline]" not in text
    rec = make_folder(tmp_path / "rec", n=1)
    (tmp_path / "m.toml").write_text(
        '[[recording]]\nrecording = "other"\nsample_id = "s"\nenvironment = "pull"\n'
    )
    rc, text = run(
        capsys, "ingest", str(rec), "--manifest", str(tmp_path / "m.toml"),
        "--out", str(tmp_path / "out"),
    )  # fmt: skip
    assert rc == 2 and "add a [[recording]] entry or CSV line" in text  # a usage mistake


def test_evaluate_refuses_an_existing_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    report = tmp_path / "report"
    report.mkdir()
    (report / "report.md").write_text("kept\n")
    rc, text = run(capsys, "evaluate", str(tmp_path / "run"), "--out", str(report))
    assert rc == 1
    assert "already exists and holds a report; choose another --out folder, or pass " in text
    assert (report / "report.md").read_text() == "kept\n"


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("--env", "bandge", "--env: the interaction environment 'bandge' is not one of bandage, "
         "lift. Did you mean 'bandage'?"),
        ("--variant", "EDOO", "--variant: the model variant 'EDOO' is not one of EDO, EDO-Net, "
         "NC, EDO1, OF, OS, OI. Did you mean 'EDO'?"),
        ("--schedule", "cosin", "--schedule: the lr schedule 'cosin' is not one of constant, "
         "cosine, onecycle. Did you mean 'cosine'?"),
    ],
)  # fmt: skip
def test_train_option_typos_get_a_suggestion(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], option: str, value: str, message: str
) -> None:
    rc, text = run(capsys, "train", str(tmp_path), "--out", str(tmp_path / "r"), option, value)
    assert rc == 2 and message in text and "re-export" not in text


def test_train_says_resume_as_an_option(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "run.json").write_text("{}")
    rc, text = run(capsys, "train", str(tmp_path), "--out", str(run_dir))
    assert rc == 1 and "pass --resume to continue it" in text and "resume=True" not in text


@pytest.mark.parametrize("command", ["extract-graphs", "smooth-forces"])
def test_an_executor_typo_gets_a_suggestion(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str
) -> None:
    rc, text = run(
        capsys, command, str(tmp_path), "--out", str(tmp_path / "o"), "--executor", "proces"
    )
    assert rc == 2 and "the executor 'proces' is not one of process, ray, serial. Did you mean "
    assert "'process'?" in text
    rc, text = run(capsys, "simulate", "--env", "pull,lfit", "--out", str(tmp_path / "s"))
    assert rc == 2 and "the environment 'lfit' is not one of pull, lift, bandage." in text


def test_wrong_stage_names_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "p.toml"
    p.write_text('[pipeline]\nstore = "store"\n[[stages]]\nstage = "split"\n')
    rc, text = run(capsys, "run", str(p), "--until", "splt")
    assert rc == 2 and "has no stage 'splt' for --until; its stages are split." in text
    assert "Did you mean 'split'?" in text
    p.write_text('[pipeline]\nstore = "store"\n[[stages]]\nstage = "splt"\n')
    rc, text = run(capsys, "run", str(p))
    assert rc == 2 and "'splt', which is not a registered stage" in text


def test_a_pipeline_name_never_becomes_a_path(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    inner = tmp_path / "a" / "b"
    inner.mkdir(parents=True)
    p = inner / "p.toml"
    for name in ("../../../x", str(tmp_path / "abs")):
        p.write_text(f'[pipeline]\nname = "{name}"\nstore = "store"\n[[stages]]\nstage = "split"\n')
        rc, text = run(capsys, "run", str(p))
        assert rc == 2 and "the pipeline name" in text and "is not allowed" in text
    assert sorted(os.listdir(tmp_path)) == ["a"] and sorted(os.listdir(inner)) == ["p.toml"]


def test_a_symlink_loop_fails_alone_and_the_batch_goes_on(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    loop = tmp_path / "rec"
    loop.mkdir()
    (loop / "c1").symlink_to("c2")
    (loop / "c2").symlink_to("c1")
    (loop / "folder.toml").write_text('clouds = "c1"\n')
    good = make_folder(tmp_path / "good", n=1)
    (tmp_path / "m.toml").write_text(
        '[[recording]]\nrecording = "rec"\nsample_id = "r1"\nenvironment = "pull"\n'
        '[[recording]]\nrecording = "good"\nsample_id = "g1"\nenvironment = "pull"\n'
    )
    out = tmp_path / "out"
    rc, text = run(
        capsys, "ingest", str(loop), str(good), "--manifest", str(tmp_path / "m.toml"),
        "--out", str(out),
    )  # fmt: skip
    assert rc == 1
    assert "the clouds folder cannot be resolved" in text and "symlink loop" in text
    assert "1 episode(s) written, 1 failed" in text
    assert (out / "g1.pull.mcap").is_file()


def test_one_bad_manifest_entry_does_not_stop_the_valid_ones(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good = make_folder(tmp_path / "good", n=1)
    bad = make_folder(tmp_path / "bad", n=1)
    (tmp_path / "m.toml").write_text(
        '[[recording]]\nrecording = "good"\nsample_id = "g1"\nenvironment = "pull"\n'
        '[[recording]]\nrecording = "bad"\nsample_id = "b1"\nenvironment = "bandge"\n'
    )
    out = tmp_path / "out"
    rc, text = run(
        capsys, "ingest", str(good), str(bad), "--manifest", str(tmp_path / "m.toml"),
        "--out", str(out),
    )  # fmt: skip
    # the valid one is written; the manifest's mistake is a usage error (exit 2)
    assert rc == 2 and "1 episode(s) written, 1 failed" in text
    assert "1 of 2 recording(s) failed, 1 of them for a mistake in the manifest" in text
    assert "[[recording]] entry 2 ('bad'): the environment 'bandge' is not one of" in text
    assert "Did you mean 'bandage'?" in text and "Fix that entry of the manifest" in text
    assert (out / "g1.pull.mcap").is_file()


def test_info_shows_a_name_with_brackets_as_written(
    episode: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    path = tmp_path / "trunc[red]file.mcap"
    shutil.copy(episode, path)
    rc, text = run(capsys, "info", str(path))
    assert rc == 0 and "trunc[red]file.mcap" in text and "rate [Hz]" in text


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["extract-graphs", "--graph-source", "cam"],
            "--graph-source: the graph source 'cam' is not one of mesh, camera. Did you mean "
            "'camera'?",
        ),
        (
            ["extract-graphs", "--sensor-model", "rgi"],
            "--sensor-model: the sensor model 'rgi' is not one of none, rig. Did you mean 'rig'?",
        ),
        (
            ["smooth-forces", "--sensor-model", "rig2"],
            "--sensor-model: the sensor model 'rig2' is not one of none, rig.",
        ),
        (["smooth-forces", "--sensor-seed", "-3"], "The sensor seed must be a non-negative"),
    ],
)
def test_a_sensor_option_typo_is_a_usage_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    command, *options = argv
    rc, text = run(capsys, command, str(tmp_path), "--out", str(tmp_path / "o"), *options)
    assert rc == 2 and message in text
    assert not (tmp_path / "o").exists()
