"""Export: shard layout, byte-identical reruns, train-only statistics, the card, refusals."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import torch

from edopipe.datasets import read_split, split
from edopipe.datasets.card import VERSION_ID_ABOUT, dataset_id, read_card
from edopipe.datasets.torchdata import load_split
from edopipe.errors import DuplicateSampleError, InputError, OutputExistsError
from edopipe.io import episodes
from edopipe.io.jsonio import STORE_KEY_ABOUT
from tests.datasets.fixtures import make_export, write_processed, write_samples


def _files(d: Path) -> dict[str, bytes]:
    return {
        p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()
    }


def test_layout_one_uncompressed_batch_per_shard(sim_export: Path) -> None:
    card = read_card(sim_export)
    assert sorted(_files(sim_export)) == sorted([*card.files, "dataset.json"])
    for split_name in ("train", "val", "test"):
        entry = card.split(split_name)
        for rel in [*entry["interactions"], entry["exploration"], entry["params"]]:
            with pa.memory_map(str(sim_export / rel)) as source:
                (batch,) = list(pa.ipc.open_stream(source))  # one batch, in the stream format
            assert batch.schema.metadata[b"edopipe.schema_version"] == b"2.0"
            assert batch.schema.metadata[b"edopipe.shard"] in (
                b"interactions",
                b"exploration",
                b"params",
            )
    with pa.memory_map(str(sim_export / "train/interactions-00000.arrow")) as source:
        batch = pa.ipc.open_stream(source).read_next_batch()
    schema = batch.schema
    assert schema.field("g0").type == pa.list_(pa.list_(pa.float32(), 3), 64)
    assert schema.field("force").type == pa.list_(pa.float32(), 12)
    assert schema.field("environment").type == pa.dictionary(pa.int8(), pa.string())
    assert schema.names == [
        "environment",
        "sample_id",
        "sample_index",
        "level",
        "g0",
        "action",
        "gt",
        "delta",
        "force",
    ]
    assert "elastic_stiffness" not in schema.names  # ground truth lives in params.arrow only


def test_rerun_is_byte_identical(sim_episodes: Path, tmp_path: Path) -> None:
    split([sim_episodes], tmp_path / "split.json")
    from edopipe.datasets import export

    files = sorted(sim_episodes.glob("*.mcap"))
    a = export(files, tmp_path / "split.json", tmp_path / "a")
    b = export(list(reversed(files)), tmp_path / "split.json", tmp_path / "b")
    assert a.version_id == b.version_id
    assert _files(tmp_path / "a") == _files(tmp_path / "b")
    c = export(files, tmp_path / "split.json", tmp_path / "c", explore_length=10)
    assert c.version_id != a.version_id


def test_episodes_in_small_chunks_give_the_same_dataset(tmp_path: Path) -> None:
    # With 2 KiB chunks every light topic spans several chunks, and chunks hold the end of one
    # topic and the start of the next: reading one topic must not leave another half read.
    from edopipe.datasets import export

    versions, contents = [], []
    for name, chunk in (("big", 1 << 20), ("small", 2048)):
        eps = write_samples(tmp_path / name, 6, chunk_size=chunk)
        with episodes.open(eps[0]) as ep:
            chunks = [set(ci.message_index_offsets) for ci in ep._f.chunk_indexes]
        # every light topic is in chunks of its own (the episode store flushes between topics)
        assert all(len(c) == 1 for c in chunks)
        assert len(chunks) == len(ep.topics) if chunk > 2048 else len(chunks) > len(ep.topics)
        split([tmp_path / name], tmp_path / f"{name}.json", seed=0)
        card = export([tmp_path / name], tmp_path / f"{name}.json", tmp_path / f"{name}-export")
        versions.append(card.version_id)
        files = _files(tmp_path / f"{name}-export")
        files.pop("dataset.json")  # the card also names the split file, which differs
        contents.append(files)
    assert versions[0] == versions[1]
    assert contents[0] == contents[1] and len(contents[0]) > 3


def test_datapoints_and_exploration_content(sim_export: Path, sim_episodes: Path) -> None:
    card = read_card(sim_export)
    t = load_split(sim_export, "train", normalised=False)
    sid = t.sample_ids[2]
    with episodes.open(sim_episodes / f"{sid}.lift.mcap") as ep:
        g = ep.graphs().positions
        a = ep.actions()
        w = ep.wrenches("/wrench_paired/")
    assert a is not None
    rows = (t.sample == 2) & (t.env == 1)  # environment code 1 = lift
    assert int(rows.sum()) == 30
    np.testing.assert_array_equal(t.gt[rows].numpy(), g)
    np.testing.assert_array_equal(t.g0[rows].numpy(), np.broadcast_to(g[0], g.shape))
    np.testing.assert_allclose(t.delta[rows].numpy(), g - g[0], atol=1e-6)
    np.testing.assert_allclose(t.action[rows].numpy(), a.value.astype(np.float32))
    np.testing.assert_allclose(t.force[rows][:, :3].numpy(), w["a"].force.astype(np.float32))
    np.testing.assert_allclose(t.force[rows][:, 9:].numpy(), w["b"].torque.astype(np.float32))
    with episodes.open(sim_episodes / f"{sid}.pull.mcap") as ep:
        pull = ep.graphs().positions
    np.testing.assert_array_equal(t.explore_graphs[2].numpy(), pull)  # 30 of 30: all of them
    assert t.explore_forces.shape == (16, 30, 12)
    assert t.params.shape == (16, 2)
    assert card.data["param_names"] == ["bending_stiffness", "elastic_stiffness"]


def test_statistics_come_from_train_only(sim_export: Path) -> None:
    st = read_card(sim_export).statistics
    assert st["split"] == "train"
    tr = load_split(sim_export, "train", normalised=False)
    pos = np.concatenate([tr.g0.numpy().reshape(-1, 3), tr.gt.numpy().reshape(-1, 3)])
    np.testing.assert_allclose(st["positions"]["mean"], pos.astype(np.float64).mean(0), rtol=1e-9)
    np.testing.assert_allclose(st["positions"]["std"], pos.astype(np.float64).std(0), rtol=1e-9)
    np.testing.assert_allclose(st["force"]["mean"], tr.force.numpy().astype(np.float64).mean(0))
    lift = tr.action[tr.env == 1].numpy().astype(np.float64)
    np.testing.assert_allclose(st["action"]["lift"]["mean"], [lift.mean()])
    np.testing.assert_allclose(st["action"]["lift"]["std"], [lift.std()])
    assert set(st["action"]) == {"lift", "bandage"}
    everything = np.concatenate(
        [
            load_split(sim_export, s, normalised=False).force.numpy()
            for s in ("train", "val", "test")
        ]
    )
    assert not np.allclose(st["force"]["mean"], everything.astype(np.float64).mean(0))
    assert st["positions"]["count"] == 2 * len(tr.g0) * 64


def test_statistics_ignore_val_and_test_content(sim_episodes: Path, tmp_path: Path) -> None:
    """Changing a val sample's data changes the dataset, not the train statistics."""
    from edopipe.datasets import export

    d = tmp_path / "e"
    shutil.copytree(sim_episodes, d)
    sf = split([d], tmp_path / "s.json").split
    a = export([d], tmp_path / "s.json", tmp_path / "a", check_hashes=False)
    victim = sf.splits["val"][0]
    write_processed(
        d, victim, "lift", stiffness=99.0, bending=sf.physical[victim]["bending_stiffness"]
    )
    b = export([d], tmp_path / "s.json", tmp_path / "b", check_hashes=False)
    assert a.version_id != b.version_id
    ca, cb = read_card(tmp_path / "a"), read_card(tmp_path / "b")
    assert ca.statistics == cb.statistics


def test_dataset_card(sim_export: Path, sim_episodes: Path) -> None:
    card = read_card(sim_export)
    d = card.data
    assert d["schema"] == "edopipe.dataset" and d["schema_version"] == "2.0"
    assert d["shard_schema_versions"] == {
        "interactions": "2.0",
        "exploration": "2.0",
        "params": "2.0",
    }
    assert d["environments"] == ["pull", "lift", "bandage"]
    assert d["graph"] == {"rows": 8, "cols": 8, "nodes": 64, "node_order": "row-major A to B"}
    assert d["force_layout"][:3] == ["a.fx", "a.fy", "a.fz"] and len(d["force_layout"]) == 12
    counts = {k: v["counts"] for k, v in d["splits"].items()}
    assert counts["train"] == {
        "samples": 16,
        "datapoints": 960,
        "by_environment": {"lift": 480, "bandage": 480},
    }
    assert counts["val"]["samples"] == counts["test"]["samples"] == 2
    assert d["shapes"]["interactions"]["g0"] == {"shape": [64, 3], "dtype": "float32"}
    assert d["shapes"]["exploration"]["graphs"] == {"shape": [30, 64, 3], "dtype": "float32"}
    lin = d["lineage"]
    split_file = read_split(sim_export.parent / "split.json")
    assert lin["split"]["id"] == split_file.id and lin["split"]["file"] == "split.json"
    assert lin["split"]["seed"] == 0 and lin["split"]["ratios"] == [0.8, 0.1, 0.1]
    assert len(lin["episodes"]) == 60
    with episodes.open(sim_episodes / "s004.bandage.mcap") as ep:
        h = ep.content_hash()
    assert {e["file"]: e["content_hash"] for e in lin["episodes"]}["s004.bandage.mcap"] == h
    assert [s["stage"] for s in lin["stages"]] == ["simulate", "extract-graphs", "smooth-forces"]
    assert lin["stages"][2]["params"] == {"window": 21, "order": 3}
    assert lin["edopipe_version"] == d["edopipe_version"]
    assert d["version_id"] == dataset_id(d) and "store_key" not in d and "code_version" not in d
    assert d["id_descriptions"] == {"version_id": VERSION_ID_ABOUT}
    text = (sim_export / "dataset.json").read_text()
    assert str(sim_export.parent) not in text  # no absolute path of this machine


def test_several_shards(sim_episodes: Path, tmp_path: Path) -> None:
    shutil.copytree(sim_episodes, tmp_path / "episodes")
    out = make_export(tmp_path, shard_rows=100)
    card = read_card(out)
    assert len(card.split("train")["interactions"]) == 10
    assert card.split("train")["shard_rows"] == [100] * 9 + [60]
    one = load_split(sim_episodes.parent / "export", "train")
    many = load_split(out, "train")
    for a, b in zip(one, many, strict=True):
        if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
            assert torch.equal(a, b)
        else:
            assert a == b


def test_sample_in_two_splits_is_refused_at_export(sim_episodes: Path, tmp_path: Path) -> None:
    from edopipe.datasets import export

    split([sim_episodes], tmp_path / "s.json")
    data = json.loads((tmp_path / "s.json").read_text())
    data["splits"]["val"].append(data["splits"]["train"][0])
    (tmp_path / "s.json").write_text(json.dumps(data))
    with pytest.raises(DuplicateSampleError, match="is in both the 'train' and the 'val' split"):
        export([sim_episodes], tmp_path / "s.json", tmp_path / "out")
    assert not (tmp_path / "out" / "dataset.json").exists()


def test_two_episodes_of_one_sample_and_environment(sim_episodes: Path, tmp_path: Path) -> None:
    from edopipe.datasets import export

    split([sim_episodes], tmp_path / "s.json")
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(sim_episodes / "s003.pull.mcap", other / "again-s003.pull.mcap")
    with pytest.raises(DuplicateSampleError, match="'s003' has two pull episodes"):
        export([sim_episodes, other], tmp_path / "s.json", tmp_path / "out")


def test_inputs_must_match_the_split(sim_episodes: Path, tmp_path: Path) -> None:
    from edopipe.datasets import export

    split([sim_episodes], tmp_path / "s.json")
    some = [p for p in sim_episodes.glob("*.mcap") if not p.name.startswith("s005.")]
    with pytest.raises(InputError, match="names samples with no episode among the inputs: s005"):
        export(some, tmp_path / "s.json", tmp_path / "out")
    extra = tmp_path / "extra"
    write_processed(extra, "new1", "pull")
    with pytest.raises(InputError, match="sample 'new1' is not in the split file"):
        export([sim_episodes, extra], tmp_path / "s.json", tmp_path / "out")
    changed = tmp_path / "changed"
    shutil.copytree(sim_episodes, changed)
    write_processed(changed, "s001", "lift", stiffness=77.0, bending=0.51)
    with pytest.raises(InputError, match="differs from the version seen by the split"):
        export([changed], tmp_path / "s.json", tmp_path / "out")


def test_missing_paired_forces_and_wrong_grid(tmp_path: Path) -> None:
    from edopipe.datasets import export

    for env in ("pull", "lift"):
        write_processed(tmp_path / "e", "a1", env, sensors=("a",))
    split([tmp_path / "e"], tmp_path / "s.json", ratios=(1.0, 0.0))
    with pytest.raises(InputError, match="no paired force of sensor"):
        export([tmp_path / "e"], tmp_path / "s.json", tmp_path / "out")
    with pytest.raises(InputError, match="graphs are 8x8, but the export asks for 4x4"):
        export([tmp_path / "e"], tmp_path / "s.json", tmp_path / "out", rows=4, cols=4)
    with pytest.raises(InputError, match="fewer observations than explore_length = 40"):
        export(
            [tmp_path / "e"], tmp_path / "s.json", tmp_path / "o", sensors=("a",), explore_length=40
        )
    res = export([tmp_path / "e"], tmp_path / "s.json", tmp_path / "o", sensors=("a",))
    assert res.datapoints["train"] == {"lift": 30, "bandage": 0}
    assert read_card(tmp_path / "o").data["force_layout"] == [
        f"a.{x}" for x in ("fx", "fy", "fz", "tx", "ty", "tz")
    ]


def test_existing_export_is_kept_unless_overwrite(
    sim_episodes: Path, sim_export: Path, tmp_path: Path
) -> None:
    from edopipe.datasets import export

    shutil.copytree(sim_export, tmp_path / "out")
    with pytest.raises(OutputExistsError):
        export([sim_episodes], sim_export.parent / "split.json", tmp_path / "out")
    export(
        [sim_episodes],
        sim_export.parent / "split.json",
        tmp_path / "out",
        overwrite=True,
        shard_rows=500,
    )
    assert sorted(_files(tmp_path / "out")) == sorted(
        [*read_card(tmp_path / "out").files, "dataset.json"]
    )


def test_an_episode_the_split_saw_must_be_exported(sim_episodes: Path, tmp_path: Path) -> None:
    from edopipe.datasets import export

    split([sim_episodes], tmp_path / "s.json")
    some = [p for p in sim_episodes.glob("*.mcap") if p.name != "s002.bandage.mcap"]
    with pytest.raises(
        InputError, match="saw episodes that are not among the inputs: s002.bandage"
    ):
        export(some, tmp_path / "s.json", tmp_path / "out")
    res = export(some, tmp_path / "s.json", tmp_path / "out", check_hashes=False)
    counts = res.datapoints
    assert sum(c["bandage"] for c in counts.values()) == 19 * 30


def test_real_bandage_without_parameters(tmp_path: Path) -> None:
    from edopipe.datasets import export

    for i in range(10):
        for env in ("pull", "bandage"):
            write_processed(tmp_path / "e", f"t{i:02d}", env, physical={}, source="real", seed=i)
    res = split([tmp_path / "e"], tmp_path / "s.json")
    assert res.counts == {"train": 8, "test": 2}
    out = export(
        [tmp_path / "e"], tmp_path / "s.json", tmp_path / "out", interaction_envs=["bandage"]
    )
    assert out.datapoints == {"train": {"bandage": 240}, "test": {"bandage": 60}}
    card = read_card(tmp_path / "out")
    assert card.data["param_names"] == [] and card.data["split_names"] == ["train", "test"]
    assert set(card.statistics["action"]) == {"bandage"}
    t = load_split(tmp_path / "out", "test")
    assert t.params.shape == (2, 0) and set(t.env.tolist()) == {2}


def test_the_id_is_the_content_and_the_store_key_is_recorded_next_to_it(
    sim_episodes: Path, sim_export: Path, tmp_path: Path
) -> None:
    from edopipe.datasets import export

    res = split([sim_episodes], tmp_path / "s.json", store_key="0123456789abcdef")
    plain = read_split(sim_export.parent / "split.json")
    assert res.split.store_key == "0123456789abcdef" and plain.store_key is None
    assert res.id == plain.id  # the same split: the cache key is not part of its id
    sf = json.loads((tmp_path / "s.json").read_text())
    assert sf["id_descriptions"]["store_key"] == STORE_KEY_ABOUT
    assert sf["id_descriptions"]["id"].startswith("id: the split's content id")
    out = export(
        [sim_episodes], tmp_path / "s.json", tmp_path / "keyed", store_key="fedcba9876543210"
    )
    card = read_card(tmp_path / "keyed")
    assert out.version_id == card.version_id == read_card(sim_export).version_id
    assert card.store_key == out.store_key == "fedcba9876543210"
    assert card.data["id_descriptions"] == {
        "version_id": VERSION_ID_ABOUT,
        "store_key": STORE_KEY_ABOUT,
    }
    # what names the software is not content: another edopipe writing the same data keeps the id
    data = dict(card.data)
    data["edopipe_version"] = "9.9.9"
    data["lineage"] = {**data["lineage"], "edopipe_version": "9.9.9"}
    assert dataset_id(data) == card.version_id
    data["statistics"] = {**data["statistics"], "split": "val"}
    assert dataset_id(data) != card.version_id


def test_the_card_says_what_the_sensor_model_did(tmp_path: Path) -> None:
    """Camera graphs and noisy forces (lineage notes of extract-graphs and smooth-forces) give
    the card a `sensors` section and each episode its graph error; exact ones give neither."""
    from tests.datasets.fixtures import ENVS, lineage, param_grid, write_processed

    camera = {"width": 424, "depth_noise_at_1m": 0.0038}
    force = {"noise_force_z": 0.15, "bias_force_z": 0.8}
    eps = tmp_path / "episodes"
    eps.mkdir()
    errors = {}
    for i, (k, b) in enumerate(param_grid(20)):
        sid = f"s{i:03d}"
        for j, env in enumerate(ENVS):
            chain = lineage(sid, env)
            e = {"mean": 1.0 + i + j, "max": 10.0 + i, "nodes": 100 + j, "invalid_nodes": j}
            if j:
                e["invalid_mean"] = 5.0 * j
            errors[(sid, env)] = e
            chain[1] = {**chain[1], "notes": {"graph_error_mm": e, "camera": camera}}
            chain[2] = {**chain[2], "notes": {"force_noise": force}}
            write_processed(eps, sid, env, stiffness=k, bending=b, seed=i, chain=chain)
    card = json.loads((make_export(tmp_path) / "dataset.json").read_text())
    nodes = sum(e["nodes"] for e in errors.values())
    mean = sum(e["mean"] * e["nodes"] for e in errors.values()) / nodes
    summary = card["sensors"]["graph_error_mm"]
    assert summary["episodes"] == 60 and summary["nodes"] == nodes
    assert summary["mean"] == pytest.approx(mean, abs=1e-4) and summary["max"] == 29.0
    assert summary["invalid_nodes"] == 20 * (0 + 1 + 2)
    assert summary["invalid_mean"] == pytest.approx((1 * 5.0 + 2 * 10.0) / 3, abs=1e-4)
    assert card["sensors"]["camera"] == [camera] and card["sensors"]["force_noise"] == [force]
    for entry in card["lineage"]["episodes"]:
        assert entry["graph_error_mm"] == errors[(entry["sample_id"], entry["environment"])]
    assert dataset_id(card) == card["version_id"]
    exact = json.loads((make_export(tmp_path / "exact") / "dataset.json").read_text())
    assert "sensors" not in exact
    assert all("graph_error_mm" not in e for e in exact["lineage"]["episodes"])
