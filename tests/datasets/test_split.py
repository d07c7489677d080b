"""Splitting by sample id: determinism, grouping, stratification, holdout, duplicates."""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edopipe.datasets import SplitFile, read_split, split
from edopipe.datasets.splitter import split_counts
from edopipe.errors import CorruptFileError, DuplicateSampleError, InputError, UsageError
from edopipe.io import episodes
from tests.datasets.fixtures import param_grid, write_processed, write_samples


@pytest.fixture(scope="module")
def grid143(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The paper's 143 samples (pull episodes only: the split reads only the metadata)."""
    d = tmp_path_factory.mktemp("g143")
    for i, (k, b) in enumerate(param_grid(143)):
        write_processed(d, f"c{i:03d}", "pull", stiffness=k, bending=b, levels=2)
    return d


def test_split_counts() -> None:
    assert split_counts(143, (0.8, 0.1, 0.1)) == [115, 14, 14]
    assert split_counts(40, (0.8, 0.2)) == [32, 8]
    assert split_counts(5, (0.8, 0.1, 0.1)) == [3, 1, 1]
    assert split_counts(2, (0.8, 0.1, 0.1)) == [2, 0, 0]


@settings(max_examples=8, deadline=None)
@given(order=st.permutations(list(range(60))), seed=st.integers(0, 2**31))
def test_deterministic_whatever_the_input_order(
    sim_episodes: Path, order: list[int], seed: int
) -> None:
    files = sorted(sim_episodes.glob("*.mcap"))
    with tempfile.TemporaryDirectory() as tmp:
        a = split(files, Path(tmp) / "a.json", seed=seed)
        b = split([files[i] for i in order], Path(tmp) / "b.json", seed=seed)
        assert a.splits == b.splits
        assert a.id == b.id
        assert (Path(tmp) / "a.json").read_bytes() == (Path(tmp) / "b.json").read_bytes()


def test_seed_changes_the_split_and_the_id(sim_episodes: Path, tmp_path: Path) -> None:
    a = split([sim_episodes], tmp_path / "a.json", seed=0)
    b = split([sim_episodes], tmp_path / "b.json", seed=1)
    assert a.splits != b.splits and a.id != b.id


def test_every_episode_of_a_sample_lands_in_the_same_split(
    sim_episodes: Path, tmp_path: Path
) -> None:
    res = split([sim_episodes], tmp_path / "s.json", seed=3)
    sf = read_split(tmp_path / "s.json")
    home = sf.split_of()
    assert sorted(home) == [f"s{i:03d}" for i in range(20)]
    per_sample: dict[str, set[str]] = {}
    for e in sf.episodes:
        per_sample.setdefault(e.sample_id, set()).add(home[e.sample_id])
    assert all(len(v) == 1 for v in per_sample.values())
    assert {e.environment for e in sf.episodes} == {"pull", "lift", "bandage"}
    assert res.counts == {"train": 16, "val": 2, "test": 2}
    data = json.loads((tmp_path / "s.json").read_text())
    assert data["ratios"] == [0.8, 0.1, 0.1] and data["seed"] == 3
    assert data["options"] == {"stratify": False, "holdout": None}
    assert len(data["episodes"]) == 60
    with episodes.open(sim_episodes / "s007.lift.mcap") as ep:
        want = ep.content_hash()
    assert {e["file"]: e["content_hash"] for e in data["episodes"]}["s007.lift.mcap"] == want


def _terciles_hold(sf: SplitFile, at_least: int) -> bool:
    """Whether val and test each hold ``at_least`` samples in every tercile of every parameter."""
    for key in ("elastic_stiffness", "bending_stiffness"):
        values = sorted({p[key] for p in sf.physical.values()})
        rank = {v: i for i, v in enumerate(values)}
        for name in ("val", "test"):
            bins = [0, 0, 0]
            for s in sf.splits[name]:
                bins[rank[sf.physical[s][key]] * 3 // len(values)] += 1
            if min(bins) < at_least:
                return False
    return True


def test_stratify_covers_the_parameter_range(grid143: Path, tmp_path: Path) -> None:
    plain = []
    for seed in range(5):
        res = split([grid143], tmp_path / f"s{seed}.json", seed=seed, stratify=True)
        assert res.counts == {"train": 115, "val": 14, "test": 14}
        assert _terciles_hold(res.split, 3), seed
        plain.append(split([grid143], tmp_path / f"p{seed}.json", seed=seed).split)
    assert not all(_terciles_hold(sf, 3) for sf in plain)  # a plain random split does not


def test_stratify_needs_parameters(tmp_path: Path) -> None:
    for i in range(4):
        write_processed(tmp_path / "e", f"r{i}", "pull", physical={}, source="real", levels=2)
    with pytest.raises(UsageError, match="physical parameters"):
        split([tmp_path / "e"], tmp_path / "s.json", stratify=True)


def test_holdout_sends_a_parameter_range_to_test(grid143: Path, tmp_path: Path) -> None:
    res = split([grid143], tmp_path / "s.json", seed=0, holdout={"elastic_stiffness": (40.0, 50.0)})
    sf = res.split
    held = {s for s, p in sf.physical.items() if 40 <= p["elastic_stiffness"] <= 50}
    assert set(sf.splits["test"]) == held and held
    for name in ("train", "val"):
        assert not held & set(sf.splits[name])
    assert len(sf.splits["train"]) + len(sf.splits["val"]) == 143 - len(held)
    assert sf.options["holdout"] == {"elastic_stiffness": [40.0, 50.0]}
    with pytest.raises(UsageError, match="No sample falls inside"):
        split([grid143], tmp_path / "t.json", holdout={"elastic_stiffness": (1000, 2000)})
    with pytest.raises(InputError, match="no physical parameter 'shear'"):
        split([grid143], tmp_path / "u.json", holdout={"shear": (0, 1)})


def test_holdout_with_stratify(grid143: Path, tmp_path: Path) -> None:
    res = split(
        [grid143],
        tmp_path / "s.json",
        stratify=True,
        holdout={"elastic_stiffness": (40.0, 50.0), "bending_stiffness": (0.0, 2.0)},
    )
    sf = res.split
    assert all(
        40 <= sf.physical[s]["elastic_stiffness"] <= 50 and sf.physical[s]["bending_stiffness"] <= 2
        for s in sf.splits["test"]
    )


def test_folds_test_every_sample_once(tmp_path: Path) -> None:
    write_samples(tmp_path / "e", 40, envs=("pull",), source="real", levels=2)
    tests: list[str] = []
    for k in range(5):
        sf = split(
            [tmp_path / "e"], tmp_path / f"f{k}.json", ratios=(0.7, 0.1, 0.2), folds=5, fold=k
        ).split
        assert sf.counts == {"train": 28, "val": 4, "test": 8}
        assert sf.options["folds"] == 5 and sf.options["fold"] == k
        tests += sf.splits["test"]
    assert sorted(tests) == sorted(set(tests)) and len(tests) == 40
    again = split(
        [tmp_path / "e"], tmp_path / "again.json", ratios=(0.7, 0.1, 0.2), folds=5, fold=3
    ).split
    assert again.id == read_split(tmp_path / "f3.json").id
    other = split(
        [tmp_path / "e"], tmp_path / "s1.json", ratios=(0.7, 0.1, 0.2), folds=5, fold=3, seed=1
    ).split
    assert other.splits["test"] != again.splits["test"]
    plain = split([tmp_path / "e"], tmp_path / "plain.json", ratios=(0.7, 0.1, 0.2)).split
    assert "folds" not in plain.options and plain.id != again.id
    two = split([tmp_path / "e"], tmp_path / "two.json", ratios=(0.75, 0.25), folds=4).split
    assert two.counts == {"train": 30, "test": 10}


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"folds": 1}, "folds must be a whole number of folds, 2 or more, not 1"),
        ({"folds": True}, "folds must be a whole number of folds, 2 or more, not True"),
        ({"folds": 5, "fold": 5}, "fold must be a whole number from 0 to 4 .* not 5"),
        ({"folds": 5, "fold": "1"}, "fold must be a whole number from 0 to 4 .* not '1'"),
        ({"fold": 2}, "fold = 2 is given without folds"),
        ({"folds": 4}, "test ratio must be 1/4 = 0.25, not 0.2"),
        ({"folds": 50, "ratios": (0.96, 0.02, 0.02)}, "40 samples, too few for 50 folds"),
        (
            {"folds": 5, "holdout": {"elastic_stiffness": (0.0, 1e9)}},
            "either a holdout range or folds",
        ),
    ],
)
def test_bad_folds(tmp_path: Path, kw: dict[str, object], match: str) -> None:
    write_samples(tmp_path / "e", 40, envs=("pull",), source="sim", levels=2)
    args: dict[str, object] = {"ratios": (0.7, 0.1, 0.2), **kw}
    with pytest.raises(UsageError, match=match):
        split([tmp_path / "e"], tmp_path / "s.json", **args)  # type: ignore[arg-type]


def test_default_ratios_for_real_data(tmp_path: Path) -> None:
    write_samples(tmp_path / "e", 40, envs=("pull",), source="real", levels=2)
    res = split([tmp_path / "e"], tmp_path / "s.json")
    assert res.counts == {"train": 32, "test": 8}
    assert res.split.ratios == (0.8, 0.2)


def test_mixed_sources_need_ratios(tmp_path: Path) -> None:
    write_processed(tmp_path / "e", "a1", "pull", source="sim", levels=2)
    write_processed(tmp_path / "e", "b1", "pull", source="real", levels=2)
    with pytest.raises(UsageError, match="mix sources"):
        split([tmp_path / "e"], tmp_path / "s.json")
    assert split([tmp_path / "e"], tmp_path / "s.json", ratios=(0.5, 0.5)).counts == {
        "train": 1,
        "test": 1,
    }


@pytest.mark.parametrize(
    ("ratios", "match"),
    [((0.5, 0.2, 0.2), "sum to 1"), ((1.0,), "Give 2 ratios"), ((0.0, 1.0), "train > 0")],
)
def test_bad_ratios(
    sim_episodes: Path, tmp_path: Path, ratios: tuple[float, ...], match: str
) -> None:
    with pytest.raises(UsageError, match=match):
        split([sim_episodes], tmp_path / "s.json", ratios=ratios)


def test_duplicate_episode_of_a_sample_is_refused(sim_episodes: Path, tmp_path: Path) -> None:
    d = tmp_path / "e"
    d.mkdir()
    shutil.copy(sim_episodes / "s001.lift.mcap", d / "s001.lift.mcap")
    shutil.copy(sim_episodes / "s001.lift.mcap", d / "copy-of-s001.lift.mcap")
    with pytest.raises(DuplicateSampleError, match="Sample 's001' has two lift episodes"):
        split([d], tmp_path / "s.json")


def test_one_sample_id_for_two_cloths_is_refused(tmp_path: Path) -> None:
    write_processed(tmp_path / "e", "x1", "pull", stiffness=10, levels=2)
    write_processed(tmp_path / "e", "x1", "lift", stiffness=20, levels=2)
    with pytest.raises(DuplicateSampleError, match="'x1' is used for two different cloths"):
        split([tmp_path / "e"], tmp_path / "s.json")


def test_a_split_file_with_a_sample_in_two_splits_is_refused(
    sim_episodes: Path, tmp_path: Path
) -> None:
    split([sim_episodes], tmp_path / "s.json")
    data = json.loads((tmp_path / "s.json").read_text())
    data["splits"]["test"].append(data["splits"]["train"][0])
    (tmp_path / "s.json").write_text(json.dumps(data))
    with pytest.raises(DuplicateSampleError, match="is in both the 'train' and the 'test' split"):
        read_split(tmp_path / "s.json")


def test_an_edited_split_file_is_detected(sim_episodes: Path, tmp_path: Path) -> None:
    split([sim_episodes], tmp_path / "s.json")
    data = json.loads((tmp_path / "s.json").read_text())
    moved = data["splits"]["train"].pop()
    data["splits"]["val"].append(moved)
    (tmp_path / "s.json").write_text(json.dumps(data))
    with pytest.raises(CorruptFileError, match="edited after"):
        read_split(tmp_path / "s.json")
    del data["digest"]  # a hand-made split is accepted
    (tmp_path / "s.json").write_text(json.dumps(data))
    assert moved in read_split(tmp_path / "s.json").splits["val"]


def test_existing_output_is_not_overwritten(sim_episodes: Path, tmp_path: Path) -> None:
    from edopipe.errors import OutputExistsError

    split([sim_episodes], tmp_path / "s.json")
    with pytest.raises(OutputExistsError):
        split([sim_episodes], tmp_path / "s.json")
    split([sim_episodes], tmp_path / "s.json", overwrite=True)


def test_no_inputs(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="No episodes"):
        split([tmp_path / "empty"], tmp_path / "s.json")


def test_a_redigested_edit_and_an_old_split_file_are_refused(
    sim_episodes: Path, tmp_path: Path
) -> None:
    from edopipe.io.jsonio import digest

    split([sim_episodes], tmp_path / "s.json")
    data = json.loads((tmp_path / "s.json").read_text())
    data["splits"]["val"].append(data["splits"]["train"].pop())
    data["digest"] = digest(data)  # re-digested, but the id no longer matches the content
    (tmp_path / "s.json").write_text(json.dumps(data))
    with pytest.raises(CorruptFileError, match=r"the split id \w+ does not match its content"):
        read_split(tmp_path / "s.json")
    old = json.loads((tmp_path / "s.json").read_text())
    old["schema_version"] = "1.0"
    old["digest"] = digest(old)
    (tmp_path / "s.json").write_text(json.dumps(old))
    with pytest.raises(CorruptFileError, match="split schema 1.0, written by an older edopipe"):
        read_split(tmp_path / "s.json")
