"""edopipe.pipeline.status: status (and run --dry-run), dag and gc, on toy stages."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from edopipe.cli.app import main
from edopipe.errors import ConfigError, CorruptFileError, InputError, LockedError, UsageError
from edopipe.pipeline.runner import run
from edopipe.pipeline.spec import registered
from edopipe.pipeline.status import State, Why, dag, status
from edopipe.store.gc import gc
from tests.pipeline.test_runner import double, toml, toy, toy_file  # noqa: F401 (toy: a fixture)


@pytest.fixture
def stages(request: pytest.FixtureRequest) -> None:
    """The three toy stages of tests.pipeline.test_runner (gen -> double -> total), registered."""
    request.getfixturevalue("toy")


def _listing(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*")) if root.exists() else []


@pytest.mark.usefixtures("stages")
def test_status_says_what_would_run_and_why_and_writes_nothing(tmp_path: Path) -> None:
    path = toy_file(tmp_path)
    st = status(path)
    assert [s.state for s in st.stages] == [State.NEVER_RUN] * 3 and not st.ref
    assert st.stages[0].reasons[0].text == "no run of this pipeline has recorded it"
    assert st.stages[1].version_id is None
    assert st.stages[1].reasons[0].text == "upstream stage 'gen' runs first"
    assert not (tmp_path / "store").exists()  # nothing written, not even the lock
    first = run(path)
    st = status(path)
    assert [s.state for s in st.stages] == [State.CACHED] * 3 and st.would_run == []
    assert [s.version_id for s in st.stages] == [s.version_id for s in first.stages]
    # a parameter: that stage is stale and says which; the next runs after it
    st = status(toy_file(tmp_path, double={"factor": 3}))
    assert [s.state for s in st.stages] == [State.CACHED, State.STALE, State.STALE]
    assert st.stages[1].reasons[0].text == "parameter `factor` changed from 2 to 3"
    assert st.stages[1].recorded == first.stages[1].version_id
    assert st.stages[2].reasons[0].kind is Why.UPSTREAM
    again = run(toy_file(tmp_path, double={"factor": 3}))
    assert again.stages[1].version_id == st.stages[1].version_id
    # back to the first parameters: cached, though the ref records the other version
    st = status(toy_file(tmp_path))
    assert st.stages[1].state is State.CACHED and st.stages[1].reasons[0].kind is Why.REF


@pytest.mark.usefixtures("stages")
def test_status_names_a_code_change_a_new_parameter_and_damage(tmp_path: Path) -> None:
    path = toy_file(tmp_path)
    r = run(path)
    with registered("double", double, "2", consumes=("raw",), produces="mid"):
        st = status(path)
    assert st.stages[1].state is State.STALE
    assert st.stages[1].reasons[0].text == "its code changed (code version 1 -> 2)"
    st = status(toy_file(tmp_path, double={"factor": 2, "extra": [1, 2]}))
    assert st.stages[1].reasons[0].text == "parameter `extra` = [1, 2] is new"
    (r.output("total") / "total.txt").write_text("66\n")
    st = status(toy_file(tmp_path))
    assert st.stages[2].state is State.STALE and st.stages[2].reasons[0].kind is Why.CORRUPT
    assert "total.txt has 3 bytes, not 2" in st.stages[2].reasons[0].text
    assert status(path, force=True).would_run == ["gen", "double", "total"]
    assert [s.id for s in status(path, until="double").stages] == ["gen", "double"]


def count(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    (out_dir / "count.txt").write_text(f"{sum(len(list(p.iterdir())) for p in inputs)}\n")


def test_status_names_a_changed_input_file(tmp_path: Path) -> None:
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "a.txt").write_text("1\n")
    text = '[pipeline]\nstore = "store"\n[[stages]]\nstage = "count"\nsources = ["rec"]\n'
    (tmp_path / "s.toml").write_text(text)
    with registered("count", count, "1", consumes=(), produces="raw"):
        run(tmp_path / "s.toml")
        (tmp_path / "rec" / "a.txt").write_text("2\n")
        st = status(tmp_path / "s.toml")
    assert st.stages[0].state is State.STALE
    assert [r.text for r in st.stages[0].reasons] == ["input source:rec changed"]


@pytest.mark.usefixtures("stages")
def test_status_json_and_run_dry_run_on_the_command_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = toy_file(tmp_path)
    run(path)
    path = toy_file(tmp_path, double={"factor": 3})
    before = _listing(tmp_path / "store")
    assert main(["status", str(path), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["schema"] == "edopipe.status" and data["ref"] is True
    assert [s["state"] for s in data["stages"]] == ["cached", "stale", "stale"]
    assert set(data["stages"][1]) == {
        "id",
        "stage",
        "state",
        "version_id",
        "recorded_version_id",
        "reasons",
    }
    assert data["stages"][1]["reasons"] == [
        {"kind": "param", "text": "parameter `factor` changed from 2 to 3"}
    ]
    assert main(["run", str(path), "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("would skip gen (gen) ")
    assert lines[1] == "would run double (double): parameter `factor` changed from 2 to 3"
    assert lines[-1] == "toy: 2 stage(s) would run, 1 skipped"
    assert _listing(tmp_path / "store") == before
    assert main(["status", str(path)]) == 0
    assert "double (double) stale" in capsys.readouterr().out
    assert main(["gc", str(tmp_path / "store"), "--dry-run"]) == 0
    assert "0 folder(s), would free 0 B; 3 version(s) kept" in capsys.readouterr().out
    assert main(["dag", str(path)]) == 0
    assert capsys.readouterr().out.splitlines()[1:] == [
        "gen (gen) <- nothing upstream",
        "double (double) <- gen",
        "total (total) <- double",
    ]


def test_dry_run_checks_every_parameter_first(tmp_path: Path) -> None:
    p = toml(tmp_path / "p.toml", [("simulate", {}), ("split", {"seeed": 1})])
    with pytest.raises(ConfigError, match="no parameter\\(s\\) 'seeed'.* Did you mean 'seed'"):
        status(p)
    assert not (tmp_path / "store").exists()


def test_dag_lists_stages_with_their_inputs_and_sources(tmp_path: Path) -> None:
    # the source need not exist yet (dag reads no data), but every stage must be known
    text = (
        '[pipeline]\nname = "d"\n[[stages]]\nstage = "simulate"\nsources = ["grid.toml"]\n'
        '[[stages]]\nstage = "extract-graphs"\n[[stages]]\nstage = "split"\n'
        '[[stages]]\nstage = "export"\n'
    )
    (tmp_path / "d.toml").write_text(text)
    lines = dag(tmp_path / "d.toml").lines()
    assert lines[1].startswith("simulate (simulate) <- nothing upstream; sources: grid.toml  # ")
    assert lines[3].startswith("split (split) <- extract-graphs  # ")
    assert lines[4].startswith("export (export) <- extract-graphs, split  # ")
    (tmp_path / "d.toml").write_text(text.replace('"split"', '"splt"'))
    with pytest.raises(UsageError, match="'splt', which is not a registered stage"):
        dag(tmp_path / "d.toml")


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


@pytest.mark.usefixtures("stages")
def test_gc_removes_only_what_no_ref_or_keep_reaches(tmp_path: Path) -> None:
    from tests.io.test_atomic import hold

    store = tmp_path / "store"
    old = run(toy_file(tmp_path))
    new = run(toy_file(tmp_path, double={"factor": 3}))
    stale = [f"{s.stage}/{s.version_id}" for s in old.stages[1:]]
    report = gc(store, dry_run=True)
    assert [r.path for r in report.removed] == stale and report.dry_run
    assert all(r.bytes > 0 for r in report.removed)
    assert report.lines()[0].startswith(f"would remove {stale[0]} (")
    assert all((store / p).is_dir() for p in stale)
    # keeping the old total keeps the old double too: it is upstream of it
    assert gc(store, keep=[stale[1]], dry_run=True).removed == ()
    assert gc(store, keep=[str(store / stale[1])], dry_run=True).removed == ()
    with pytest.raises(ConfigError, match="--keep 'total/nope' names no version in"):
        gc(store, keep=["total/nope"], dry_run=True)
    # a live run's partial folder stays; a dead one's goes
    holder = hold(store)
    live = store / "double" / f".abc.partial-{holder.pid}"
    dead = store / "double" / f".abc.partial-{_dead_pid()}"
    live.mkdir()
    dead.mkdir()
    try:
        with pytest.raises(LockedError, match=f"pid {holder.pid}"):
            gc(store)
        assert all((store / p).is_dir() for p in stale)
        report = gc(store, dry_run=True)
        assert f"double/{dead.name}" in [r.path for r in report.removed]
        assert f"double/{live.name}" not in [r.path for r in report.removed]
    finally:
        holder.kill()
        holder.wait()
    live.rename(store / "double" / f".abc.partial-{os.getpid()}")  # ours: never removed
    report = gc(store)
    assert sorted(r.path for r in report.removed) == sorted([*stale, f"double/{dead.name}"])
    assert not any((store / p).exists() for p in stale) and not dead.exists()
    assert (store / "double" / f".abc.partial-{os.getpid()}").is_dir()
    assert all(s.out_dir.is_dir() for s in new.stages)
    assert run(toy_file(tmp_path, double={"factor": 3})).ran == []


def test_gc_refuses_an_unreadable_ref(tmp_path: Path) -> None:
    (tmp_path / "refs").mkdir(parents=True)
    (tmp_path / "refs" / "x.json").write_text("{")
    with pytest.raises(CorruptFileError, match="gc removes nothing while it cannot tell"):
        gc(tmp_path, dry_run=True)
    with pytest.raises(InputError, match="The store .* does not exist"):
        gc(tmp_path / "nope")
