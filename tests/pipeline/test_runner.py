"""edopipe.pipeline.runner: skip, rerun downstream, corrupt-cache rebuild, lock, resume, real
stages."""

from __future__ import annotations

import json
import os
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from edopipe.datasets import torchdata as data
from edopipe.datasets.versions import diff, lineage, verify
from edopipe.errors import ConfigError, LockedError, UsageError
from edopipe.pipeline.file import load_pipeline
from edopipe.pipeline.runner import StageError, StageStatus, run
from edopipe.pipeline.spec import STAGES, registered
from edopipe.pipeline.stages import register_builtin
from edopipe.store.files import MANIFEST_NAME
from tests.datasets.fixtures import write_samples

CALLS: list[str] = []
KILL: dict[str, bool] = {"total": False}
ROOT = Path(__file__).resolve().parents[2]
register_builtin()  # the built-in stages, before the tests register their own


def gen(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    CALLS.append("gen")
    for i in range(int(params.get("n", 3))):
        (out_dir / f"item{i}.txt").write_text(f"{int(params.get('value', 1)) * i}\n")


def double(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    CALLS.append("double")
    for p in inputs:
        (out_dir / p.name).write_text(f"{int(p.read_text()) * int(params.get('factor', 2))}\n")


def total(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    CALLS.append("total")
    (out_dir / "partial.txt").write_text("half done")
    if KILL["total"]:
        os.kill(os.getpid(), signal.SIGKILL)
    if params.get("fail"):
        raise ValueError("the toy stage failed on purpose")
    (out_dir / "partial.txt").unlink()
    (out_dir / "total.txt").write_text(f"{sum(int(p.read_text()) for p in inputs)}\n")


@pytest.fixture
def toy() -> Iterator[list[str]]:
    """Three dummy stages gen -> double -> total, registered for the test."""
    CALLS.clear()
    KILL["total"] = False
    with (
        registered("gen", gen, "1", consumes=(), produces="raw"),
        registered("double", double, "1", consumes=("raw",), produces="mid"),
        registered("total", total, "1", consumes=("mid",), produces="final"),
    ):
        yield CALLS


def toml(path: Path, stages: list[tuple[str, dict[str, Any]]], name: str = "toy") -> Path:
    """Write a pipeline file with ``stages`` (name, params) and store "store" beside it."""
    lines = ["[pipeline]", f'name = "{name}"', 'store = "store"', ""]
    for stage, params in stages:
        lines += ["[[stages]]", f'stage = "{stage}"', "[stages.params]"]
        lines += [f"{k} = {json.dumps(v)}" for k, v in params.items()]
        lines.append("")
    path.write_text("\n".join(lines))
    return path


def toy_file(tmp_path: Path, **over: dict[str, Any]) -> Path:
    params = {"gen": {"n": 3, "value": 1}, "double": {"factor": 2}, "total": {}}
    for k, v in over.items():
        params[k] = v
    return toml(tmp_path / "toy.toml", list(params.items()))


def test_first_run_runs_and_second_run_skips(toy: list[str], tmp_path: Path) -> None:
    r1 = run(toy_file(tmp_path))
    assert [s.status for s in r1.stages] == [StageStatus.RAN] * 3 and toy == [
        "gen",
        "double",
        "total",
    ]
    assert (r1.output("total") / "total.txt").read_text() == "6\n"
    assert r1.output("gen") == tmp_path / "store" / "gen" / r1.stages[0].version_id
    for s in r1.stages:
        assert verify(s.out_dir) == []
        assert (s.out_dir / MANIFEST_NAME).is_file()
    toy.clear()
    r2 = run(toy_file(tmp_path))
    assert r2.skipped == ["gen", "double", "total"] and toy == []
    assert [s.version_id for s in r2.stages] == [s.version_id for s in r1.stages]
    assert all("unchanged" in line for line in r2.lines())
    ref = json.loads((tmp_path / "store" / "refs" / "toy.json").read_text())
    assert [s["version_id"] for s in ref["stages"]] == [s.version_id for s in r1.stages]


def test_a_changed_param_reruns_that_stage_and_downstream_only(
    toy: list[str], tmp_path: Path
) -> None:
    r1 = run(toy_file(tmp_path))
    toy.clear()
    r2 = run(toy_file(tmp_path, double={"factor": 3}))
    assert r2.skipped == ["gen"] and r2.ran == ["double", "total"] and toy == ["double", "total"]
    assert (r2.output("total") / "total.txt").read_text() == "9\n"
    # the old versions are kept beside the new ones
    assert sorted(p.name for p in (tmp_path / "store" / "double").iterdir()) == sorted(
        [r1.stages[1].version_id, r2.stages[1].version_id]
    )
    assert (r1.output("total") / "total.txt").read_text() == "6\n"
    toy.clear()
    r3 = run(toy_file(tmp_path))  # back to the first parameters: everything is cached
    assert r3.skipped == ["gen", "double", "total"] and toy == []


def test_execution_params_do_not_change_the_version(toy: list[str], tmp_path: Path) -> None:
    r1 = run(toy_file(tmp_path, gen={"n": 3, "value": 1, "workers": 1}))
    r2 = run(toy_file(tmp_path, gen={"n": 3, "value": 1, "workers": 8}))
    assert r2.skipped == ["gen", "double", "total"]
    assert r1.stages[0].version_id == r2.stages[0].version_id


def test_an_upstream_output_that_does_not_change_keeps_downstream(
    toy: list[str], tmp_path: Path
) -> None:
    run(toy_file(tmp_path))
    toy.clear()
    r = run(toy_file(tmp_path), force=True)
    assert r.ran == ["gen", "double", "total"]  # forced, identical bytes, same versions
    assert all(verify(s.out_dir) == [] for s in r.stages)


def test_a_corrupt_cache_entry_is_rebuilt(toy: list[str], tmp_path: Path) -> None:
    r1 = run(toy_file(tmp_path))
    bad = r1.output("double") / "item2.txt"
    bad.write_text("5\n")  # same size, different byte
    toy.clear()
    r2 = run(toy_file(tmp_path))
    st = {s.id: s for s in r2.stages}
    assert st["double"].status is StageStatus.REBUILT
    assert "item2.txt" in st["double"].note and "byte 0" in st["double"].note
    assert st["gen"].status is StageStatus.SKIPPED and st["total"].status is StageStatus.SKIPPED
    assert toy == ["double"] and bad.read_text() == "4\n"
    (r1.output("total") / MANIFEST_NAME).unlink()
    toy.clear()
    r3 = run(toy_file(tmp_path))
    assert {s.id: s.status for s in r3.stages}["total"] is StageStatus.REBUILT and toy == ["total"]


def test_a_second_run_is_refused_while_the_store_is_locked(toy: list[str], tmp_path: Path) -> None:
    from tests.io.test_atomic import hold

    path = toy_file(tmp_path)
    holder = hold(tmp_path / "store")
    try:
        with pytest.raises(LockedError, match=f"pid {holder.pid}"):
            run(path)
        assert toy == []
    finally:
        holder.kill()
        holder.wait()
    # the holder is dead now: the kernel released its lock
    r = run(path)
    assert r.ran == ["gen", "double", "total"]
    assert not (tmp_path / "store" / ".edopipe.lock").exists()


def test_a_killed_run_resumes_where_it_stopped(toy: list[str], tmp_path: Path) -> None:
    path = toy_file(tmp_path)
    pid = os.fork()
    if pid == 0:  # the child is killed inside the third stage
        try:
            KILL["total"] = True
            run(path)
        finally:
            os._exit(3)
    _, status = os.waitpid(pid, 0)
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL
    store = tmp_path / "store"
    assert (store / ".edopipe.lock").read_text() == str(pid)
    partial = [p.name for p in (store / "total").iterdir()]
    assert len(partial) == 1 and partial[0].endswith(f".partial-{pid}")
    toy.clear()
    r = run(path)
    assert r.skipped == ["gen", "double"] and r.ran == ["total"] and toy == ["total"]
    assert r.cleared == (f"total/{partial[0]}",)
    assert [p.name for p in (store / "total").iterdir()] == [r.stages[2].version_id]
    assert (r.output("total") / "total.txt").read_text() == "6\n"


def test_a_failing_stage_keeps_the_earlier_outputs(toy: list[str], tmp_path: Path) -> None:
    with pytest.raises(StageError, match="Stage 'total' .* failed with ValueError: the toy stage"):
        run(toy_file(tmp_path, total={"fail": True}))
    assert not any((tmp_path / "store" / "total").iterdir())
    assert not (tmp_path / "store" / ".edopipe.lock").exists()
    toy.clear()
    r = run(toy_file(tmp_path))
    assert r.skipped == ["gen", "double"] and r.ran == ["total"]


def test_until_runs_a_prefix(toy: list[str], tmp_path: Path) -> None:
    r = run(toy_file(tmp_path), until="double")
    assert [s.id for s in r.stages] == ["gen", "double"]
    with pytest.raises(UsageError, match="has no stage 'nope' for --until; its stages are"):
        run(toy_file(tmp_path), until="nope")
    with pytest.raises(UsageError, match="Did you mean 'double'"):
        run(toy_file(tmp_path), until="doubel")


def test_pipeline_file_errors(toy: list[str], tmp_path: Path) -> None:
    p = toml(tmp_path / "a.toml", [("gen", {}), ("simulate-nothing", {})])
    with pytest.raises(
        UsageError, match="'simulate-nothing', which is not a registered stage .* Did you mean"
    ):
        run(p)
    p = toml(tmp_path / "b.toml", [("total", {})])
    with pytest.raises(ConfigError, match="reads 'mid', but no earlier stage produces it"):
        run(p)
    (tmp_path / "c.toml").write_text('[[stages]]\nstage = "gen"\nparam = 1\n')
    with pytest.raises(
        ConfigError, match="unknown stage key\\(s\\) 'param'.* Did you mean 'params'"
    ):
        load_pipeline(tmp_path / "c.toml")
    (tmp_path / "d.toml").write_text('[[stages]]\nstage = "gen"\n[[stages]]\nstage = "gen"\n')
    with pytest.raises(ConfigError, match="used twice"):
        load_pipeline(tmp_path / "d.toml")
    (tmp_path / "e.toml").write_text("[[stages]\n")
    with pytest.raises(ConfigError, match="not a valid TOML"):
        load_pipeline(tmp_path / "e.toml")
    with pytest.raises(ConfigError, match="does not exist"):
        load_pipeline(tmp_path / "missing.toml")


def count_files(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    (out_dir / "count.txt").write_text(f"{sum(len(list(p.iterdir())) for p in inputs)}\n")


def test_sources_are_hashed(tmp_path: Path) -> None:
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "a.txt").write_text("1\n")
    text = '[pipeline]\nstore = "store"\n[[stages]]\nstage = "count"\nsources = ["rec"]\n'
    (tmp_path / "s.toml").write_text(text)
    with registered("count", count_files, "1", consumes=(), produces="raw"):
        r1 = run(tmp_path / "s.toml")
        assert r1.ran == ["count"]
        m = json.loads((r1.output("count") / MANIFEST_NAME).read_text())
        assert m["inputs"][0]["name"] == "source:rec" and m["inputs"][0]["path"] == "rec"
        assert run(tmp_path / "s.toml").skipped == ["count"]
        (tmp_path / "rec" / "a.txt").write_text("2\n")
        r2 = run(tmp_path / "s.toml")
        assert r2.ran == ["count"] and r2.stages[0].version_id != r1.stages[0].version_id
        (tmp_path / "s.toml").write_text(text.replace('"rec"', '"gone"'))
        with pytest.raises(ConfigError, match="the source 'gone' does not exist"):
            run(tmp_path / "s.toml")


def test_the_lineage_follows_a_store_version_named_as_sources(
    toy: list[str], tmp_path: Path
) -> None:
    first = run(toy_file(tmp_path)).output("gen")
    (tmp_path / "b").mkdir()
    text = '[pipeline]\nstore = "store"\n[[stages]]\nstage = "count"\nsources = [{}]\n'
    with registered("count", count_files, "1", consumes=(), produces="raw"):
        out = run(toml_text(tmp_path / "b" / "abs.toml", text.format(json.dumps(str(first)))))
        lin = lineage(out.output("count"))
        assert lin.stages() == ["gen", "count"]
        assert lin.folders() == {"gen": first, "count": out.output("count")}
        assert lin.steps[0].params["n"] == 3 and "sources: " in lin.steps[1].note
        # a path relative to the pipeline file is not named by the manifest: left as a note
        rel = run(toml_text(tmp_path / "rel.toml", text.format(f'"store/gen/{first.name}"')))
        assert lineage(rel.output("count")).stages() == ["count"]


def toml_text(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


# --------------------------------------------------------------------------------------------
# The real split and export stages, fed by a dummy episode stage


def episodes_stage(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    write_samples(out_dir, int(params["samples"]))


def train_stage(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    card = next(p for p in inputs if p.name == "dataset.json")
    ds = data.InteractionDataset(card.parent, "train")
    (out_dir / "model.json").write_text(
        json.dumps({"dataset": data.dataset_version(card.parent), "n": len(ds)})
    )


def test_split_and_export_in_a_pipeline(tmp_path: Path) -> None:
    stages: list[tuple[str, dict[str, Any]]] = [
        ("episodes", {"samples": 10}),
        ("split", {"seed": 0, "ratios": [0.8, 0.1, 0.1], "stratify": True}),
        ("export", {"rows": 8, "cols": 8, "explore_length": 30}),
        ("train", {"epochs": 1}),
    ]
    with (
        registered("episodes", episodes_stage, "1", consumes=(), produces="episodes"),
        registered("train", train_stage, "1", consumes=("dataset",), produces="model"),
    ):
        r1 = run(toml(tmp_path / "p.toml", stages, name="real"))
        assert r1.ran == ["episodes", "split", "export", "train"]
        exp = r1.output("export")
        assert verify(exp) == []
        # the card and the split file name both ids: the store key is the folder's name
        card = json.loads((exp / "dataset.json").read_text())
        assert card["store_key"] == exp.name == r1.stages[2].version_id != card["version_id"]
        split_file = json.loads((r1.output("split") / "split.json").read_text())
        assert split_file["store_key"] == r1.stages[1].version_id != split_file["id"]
        assert set(card["id_descriptions"]) == {"version_id", "store_key"}
        model = json.loads((r1.output("train") / "model.json").read_text())
        assert model["dataset"] == data.dataset_version(exp) and model["n"] == 480
        lin = lineage(r1.output("train"))
        assert lin.stages() == ["episodes", "split", "export", "train"]
        assert [s.version_id for s in lin.steps] == [s.version_id for s in r1.stages]
        assert lin.steps[1].params["stratify"] is True
        for f in (tmp_path / "store").rglob("*.json"):
            assert str(tmp_path) not in f.read_text(), f  # no absolute path of this machine
        r2 = run(tmp_path / "p.toml")
        assert r2.skipped == ["episodes", "split", "export", "train"]
        stages[1] = ("split", {"seed": 1, "ratios": [0.8, 0.1, 0.1], "stratify": True})
        r3 = run(toml(tmp_path / "p.toml", stages, name="real"))
        assert r3.skipped == ["episodes"] and r3.ran == ["split", "export", "train"]
        dd = diff(r1.output("export"), r3.output("export"))
        assert any(p.key == "split.seed" for p in dd.params) and dd.moved
        assert len(list((tmp_path / "store" / "export").iterdir())) == 2
        stages[2] = ("export", {"rows": 8, "cols": 8, "explore_lenght": 30})
        stages[0] = ("episodes", {"samples": 11})
        with pytest.raises(
            ConfigError,
            match="no parameter\\(s\\) 'explore_lenght'.* Did you mean 'explore_length'",
        ):
            run(toml(tmp_path / "p.toml", stages, name="real"))
        assert len(list((tmp_path / "store" / "episodes").iterdir())) == 1  # refused before any ran


def test_split_and_export_are_registered() -> None:
    assert STAGES["split"].keyed and STAGES["export"].keyed
    assert STAGES["split"].produces == "split" and STAGES["export"].consumes == (
        "episodes",
        "split",
    )


@pytest.mark.parametrize("name", ["sim-quick", "sim-paper", "sim-paper-subset", "real-bandage"])
def test_shipped_pipelines_parse(name: str) -> None:
    pipe = load_pipeline(ROOT / "pipelines" / f"{name}.toml")
    order = [s.stage for s in pipe.stages]
    assert order[0] in ("simulate", "ingest")
    assert order[1:5] == ["extract-graphs", "smooth-forces", "split", "export"]
    assert pipe.store == ROOT / "pipelines" / ".." / "data" / "store"
    sp = next(s for s in pipe.stages if s.stage == "split")
    if name == "real-bandage":
        assert sp.params["ratios"] == [0.7, 0.1, 0.2]  # 80/20, val taken from the 80
        ex = next(s for s in pipe.stages if s.stage == "export")
        assert ex.params["interaction_envs"] == ["bandage"]
    elif name in ("sim-quick", "sim-paper-subset"):
        # 60/20/20: 2 unseen test cloths of sim-quick's 12, 8 of the subset's 42
        assert sp.params["ratios"] == [0.6, 0.2, 0.2]
    else:
        assert sp.params["ratios"] == [0.8, 0.1, 0.1]


def test_stages_on_ray_share_one_ray_for_the_run(
    toy: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ray starts (or connects) once per pipeline run, not once per stage: each start costs
    seconds. A local Ray gets the most workers any ray stage asks for."""
    from edopipe.runtime import raytasks

    ray = pytest.importorskip("ray")
    starts: list[int] = []
    monkeypatch.setattr(raytasks, "_connect", lambda r, w: starts.append(w) or False)
    monkeypatch.setattr(ray, "is_initialized", lambda: bool(starts))
    over = {"gen": {"executor": "ray", "workers": 3}, "double": {"executor": "ray"}}
    run(toy_file(tmp_path, **over))
    assert toy == ["gen", "double", "total"]
    assert starts == [3]
    starts.clear()
    run(toy_file(tmp_path), force=True)  # no stage on Ray: Ray is never touched
    assert starts == []
