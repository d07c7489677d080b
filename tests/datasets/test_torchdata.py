"""edopipe.datasets.torchdata: Datasets, stock and batched loaders, zero-copy reads, whole-split
tensors, refusals, and the shards as Hugging Face datasets."""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import pytest
import torch
from torch.utils.data import DataLoader, default_collate

from edopipe.datasets import shards
from edopipe.datasets import torchdata as data
from edopipe.datasets.card import ENVIRONMENTS, read_card
from edopipe.errors import CorruptFileError, DuplicateSampleError, EdopipeError, UsageError
from edopipe.io.jsonio import digest
from edopipe.store.files import sha256_file
from tests.datasets.fixtures import make_export


@pytest.fixture(scope="module")
def exported(sim_export: Path) -> Path:
    """The shared export of 20 synthetic samples (read-only)."""
    return sim_export


def _copy(exported: Path, tmp_path: Path) -> Path:
    d = tmp_path / "export"
    shutil.copytree(exported, d)
    return d


def test_interaction_items_and_batches(exported: Path) -> None:
    ds = data.InteractionDataset(exported, "train", normalised=False)
    assert len(ds) == 960
    item = ds[5]
    assert {k: tuple(v.shape) for k, v in item.items()} == {
        "g0": (64, 3),
        "gt": (64, 3),
        "delta": (64, 3),
        "action": (),
        "force": (12,),
        "sample": (),
        "env": (),
        "level": (),
    }
    assert item["g0"].dtype == torch.float32 and item["sample"].dtype == torch.int64
    idx = [3, 900, 17, 5]
    batch = ds[idx]
    stacked = default_collate([ds[i] for i in idx])
    assert batch.keys() == stacked.keys()
    for k in batch:
        assert torch.equal(batch[k], stacked[k]), k
    assert torch.allclose(item["delta"], item["gt"] - item["g0"], atol=1e-6)
    assert ds.sample_ids[int(item["sample"])] in read_card(exported).split("train")["samples"]


def test_loader_batches_with_exploration_and_params(exported: Path) -> None:
    ds = data.InteractionDataset(exported, "train", env="lift", explore=10, with_params=True)
    assert len(ds) == 480
    assert bool((ds[list(range(480))]["env"] == 1).all())
    batches = list(data.loader(ds, batch_size=256, seed=1))
    assert [len(b["g0"]) for b in batches] == [256, 224]
    b = batches[0]
    assert b["explore_graphs"].shape == (256, 10, 64, 3)
    assert b["explore_forces"].shape == (256, 10, 12)
    assert b["params"].shape == (256, 2)
    again = next(iter(data.loader(ds, batch_size=256, seed=1)))
    assert torch.equal(again["sample"], b["sample"])
    with pytest.raises(UsageError, match="explore must be between 1 and the recorded 30"):
        data.InteractionDataset(exported, "train", explore=31)
    with pytest.raises(UsageError, match="the environment 'fold' is not one of lift, bandage"):
        data.InteractionDataset(exported, "train", env="fold")
    with pytest.raises(UsageError, match="is not one of lift, bandage. Did you mean 'lift'"):
        data.load_split(exported, "train", env="lfit")
    with pytest.raises(UsageError, match="has no pull datapoints: the pull episodes are the expl"):
        data.InteractionDataset(exported, "train", env="pull")
    with pytest.raises(UsageError, match="the environment 'Lift' is not one of"):
        data.sample_params(exported, "train", env="Lift")
    with pytest.raises(UsageError, match="has no split 'dev'"):
        data.InteractionDataset(exported, "dev")


def test_exploration_dataset(exported: Path) -> None:
    ds = data.ExplorationDataset(exported, "val", T=4, with_params=True, normalised=False)
    assert len(ds) == 2
    item = ds[1]
    assert item["graphs"].shape == (4, 64, 3) and item["forces"].shape == (4, 12)
    assert item["actions"].shape == (4,) and item["params"].shape == (2,)
    t = data.load_split(exported, "val", normalised=False)
    assert torch.equal(item["graphs"], t.explore_graphs[1, :4])
    assert torch.equal(ds[[1]]["params"][0], t.params[1])


def _inside(t: torch.Tensor, shard: shards._Shard) -> bool:
    start = t.untyped_storage().data_ptr()
    return shard._base <= start < shard._base + len(shard._mm)


def _mapped_file(address: int) -> str | None:
    """The file mapped at ``address`` in this process (from /proc/self/maps), if any."""
    for line in Path("/proc/self/maps").read_text().splitlines():
        parts = line.split(maxsplit=5)
        lo, hi = (int(x, 16) for x in parts[0].split("-"))
        if lo <= address < hi:
            return parts[5] if len(parts) == 6 else None
    return None


def test_reads_are_zero_copy_views_of_the_mapped_shard(exported: Path) -> None:
    ds = data.InteractionDataset(exported, "train", normalised=False)
    shard = ds.export.shards[0]
    item = ds[7]
    for k in ("g0", "gt", "delta", "force"):
        assert _inside(item[k], shard), k
    full = ds.export.columns["g0"].whole()
    assert item["g0"].data_ptr() == full[7].data_ptr()
    t = data.load_split(exported, "train", normalised=False)
    shard_file = str((exported / "train/interactions-00000.arrow").resolve())
    assert _mapped_file(t.g0.data_ptr()) == shard_file
    assert _mapped_file(t.force.data_ptr()) == shard_file
    assert _mapped_file(t.explore_graphs.data_ptr()) == str(
        (exported / "train/exploration.arrow").resolve()
    )
    assert _mapped_file(torch.zeros(10).data_ptr()) != shard_file
    ex = shards._Export(exported, "train", verify=False)
    whole = ex.columns["gt"].whole()
    assert _inside(whole, ex.shards[0])
    assert _inside(ex.explore["graphs"], ex.explore_shard)


def test_writing_into_a_view_never_reaches_the_file(exported: Path, tmp_path: Path) -> None:
    d = _copy(exported, tmp_path)
    before = sha256_file(d / "train/interactions-00000.arrow")
    ds = data.InteractionDataset(d, "train", normalised=False)
    item = ds[0]
    item["g0"].add_(1000.0)
    del ds, item
    assert sha256_file(d / "train/interactions-00000.arrow") == before


def test_normalised_items_use_train_statistics_of_their_environment(exported: Path) -> None:
    ds = data.InteractionDataset(exported, "train")
    b = ds[list(range(len(ds)))]
    for code in (1, 2):  # lift and bandage: each normalised with its own train statistics
        m = b["env"] == code
        pos = torch.cat([b["g0"][m].reshape(-1, 3), b["gt"][m].reshape(-1, 3)]).double()
        assert torch.allclose(pos.mean(0), torch.zeros(3, dtype=torch.float64), atol=1e-4)
        std = pos.std(0, correction=0)
        assert torch.allclose(std, torch.ones(3, dtype=torch.float64), atol=1e-3)
        delta = b["delta"][m].reshape(-1, 3).double()
        assert torch.allclose(delta.mean(0), torch.zeros(3, dtype=torch.float64), atol=1e-4)
        a = b["action"][m].double()
        assert abs(float(a.mean())) < 1e-5 and abs(float(a.std(correction=0)) - 1) < 1e-4
    raw = data.InteractionDataset(exported, "train", normalised=False)
    st = shards.statistics(exported)
    i = raw[11]
    env = ENVIRONMENTS[int(i["env"])]
    want = (i["force"] - st[f"force/{env}"][0]) / st[f"force/{env}"][1]
    assert torch.allclose(ds[11]["force"], want, atol=1e-5)
    assert torch.equal(st["force"][0][int(i["env"])], st[f"force/{env}"][0])
    t = data.load_split(exported, "train")  # normalised, as the datasets are by default
    assert torch.allclose(t.g0, b["g0"], atol=1e-5)
    assert torch.allclose(t.delta, b["delta"], atol=1e-5)
    assert torch.allclose(t.force, b["force"], atol=1e-5)
    assert torch.allclose(t.action, b["action"], atol=1e-5)
    # one environment: the same values, its statistics taken once
    one = data.InteractionDataset(exported, "train", env="bandage")
    mb = b["env"] == ENVIRONMENTS.index("bandage")
    assert torch.allclose(one[list(range(len(one)))]["g0"], b["g0"][mb], atol=1e-6)
    tb = data.load_split(exported, "train", "bandage", normalised=True)
    assert torch.allclose(tb.delta, b["delta"][mb], atol=1e-5)


def test_load_split(exported: Path) -> None:
    t = data.load_split(exported, "test", device="cpu", normalised=False)
    assert t.g0.shape == (120, 64, 3) and t.action.shape == (120,) and t.force.shape == (120, 12)
    assert t.explore_graphs.shape == (2, 30, 64, 3) and t.explore_forces.shape == (2, 30, 12)
    assert t.params.shape == (2, 2) and len(t.sample_ids) == 2
    assert int(t.sample.max()) == 1 and set(t.env.tolist()) == {1, 2}
    lift = data.load_split(exported, "test", env="lift")
    assert len(lift.g0) == 60 and set(lift.env.tolist()) == {1}
    card = read_card(exported)
    names = card.data["param_names"]
    assert t.params[0, names.index("elastic_stiffness")] > 0


def test_dataset_version(exported: Path) -> None:
    assert (
        data.dataset_version(exported)
        == json.loads((exported / "dataset.json").read_text())["version_id"]
    )


def test_datasets_pickle_for_worker_processes(exported: Path) -> None:
    ds = data.InteractionDataset(exported, "val", env="bandage", explore=3)
    back = pickle.loads(pickle.dumps(ds))
    assert len(back) == len(ds) and torch.equal(back[4]["g0"], ds[4]["g0"])
    xs = pickle.loads(pickle.dumps(data.ExplorationDataset(exported, "val", T=2)))
    assert xs[0]["graphs"].shape == (2, 64, 3)


def test_refuses_an_incomplete_export(exported: Path, tmp_path: Path) -> None:
    d = _copy(exported, tmp_path)
    (d / "dataset.json").unlink()
    with pytest.raises(EdopipeError, match="is not a complete export: it has no dataset.json"):
        data.InteractionDataset(d, "train")
    d2 = _copy(exported, tmp_path / "b")
    (d2 / "dataset.json").write_text("{not json")
    with pytest.raises(CorruptFileError, match="is not a valid dataset card"):
        data.load_split(d2, "train")
    d3 = _copy(exported, tmp_path / "c")
    (d3 / "val/exploration.arrow").unlink()
    with pytest.raises(CorruptFileError, match="val/exploration.arrow is missing"):
        data.ExplorationDataset(d3, "train")
    d4 = _copy(exported, tmp_path / "d")
    shard = d4 / "train/interactions-00000.arrow"
    shard.write_bytes(shard.read_bytes()[:-10])
    with pytest.raises(CorruptFileError, match="has .* bytes, not"):
        data.InteractionDataset(d4, "train")
    with pytest.raises(EdopipeError, match="does not exist"):
        data.dataset_version(tmp_path / "missing")


def test_refuses_a_changed_shard_when_asked_to_verify(exported: Path, tmp_path: Path) -> None:
    d = _copy(exported, tmp_path)
    shard = d / "train/interactions-00000.arrow"
    raw = bytearray(shard.read_bytes())
    raw[len(raw) // 2] ^= 1
    shard.write_bytes(bytes(raw))
    data.InteractionDataset(d, "train")  # sizes match: the quick check passes
    with pytest.raises(CorruptFileError, match="interactions-00000.arrow changed"):
        data.InteractionDataset(d, "train", verify=True)


def test_refuses_an_edited_card(exported: Path, tmp_path: Path) -> None:
    d = _copy(exported, tmp_path)
    card = json.loads((d / "dataset.json").read_text())
    card["statistics"]["force"]["mean"][0] = 5.0
    (d / "dataset.json").write_text(json.dumps(card))
    with pytest.raises(CorruptFileError, match="was altered after export"):
        data.InteractionDataset(d, "train")


def test_a_sample_in_two_splits_is_refused_at_load(exported: Path, tmp_path: Path) -> None:
    d = _copy(exported, tmp_path)
    card = json.loads((d / "dataset.json").read_text())
    card["splits"]["test"]["samples"].append(card["splits"]["train"]["samples"][0])
    card["digest"] = digest(card)  # even a consistently re-signed card is refused
    (d / "dataset.json").write_text(json.dumps(card))
    with pytest.raises(DuplicateSampleError, match="is in both the 'train' and the 'test' split"):
        data.load_split(d, "train")


def test_a_shard_swapped_between_splits_is_refused(exported: Path, tmp_path: Path) -> None:
    d = _copy(exported, tmp_path)
    card = json.loads((d / "dataset.json").read_text())
    card["splits"]["val"]["interactions"] = card["splits"]["test"]["interactions"]
    card["digest"] = digest(card)
    (d / "dataset.json").write_text(json.dumps(card))
    with pytest.raises(DuplicateSampleError, match="does not list in the 'val' split"):
        data.InteractionDataset(d, "val")


def test_an_empty_split_reads_as_empty(tmp_path: Path) -> None:
    out = make_export(tmp_path, 2)  # 80/10/10 of 2 samples: val and test are empty
    ds = data.InteractionDataset(out, "val")
    assert len(ds) == 0 and list(data.loader(ds, 4)) == []
    t = data.load_split(out, "test")
    assert t.g0.shape == (0, 64, 3) and t.explore_graphs.shape == (0, 30, 64, 3)
    assert len(data.ExplorationDataset(out, "val")) == 0


def test_a_stock_dataloader_batches_items_with_the_default_collate(exported: Path) -> None:
    ds = data.InteractionDataset(exported, "train", explore=4, with_params=True, normalised=False)
    first = next(iter(DataLoader(ds, batch_size=16)))
    want = ds[list(range(16))]
    assert first.keys() == want.keys()
    for k in want:
        assert torch.equal(first[k], want[k]), k
    norm = data.InteractionDataset(exported, "train")
    batches = list(DataLoader(norm, batch_size=100, shuffle=True, num_workers=0))
    assert [len(b["g0"]) for b in batches] == [100] * 9 + [60]
    xs = next(iter(DataLoader(data.ExplorationDataset(exported, "train", T=3), batch_size=5)))
    assert xs["graphs"].shape == (5, 3, 64, 3) and xs["sample"].tolist() == [0, 1, 2, 3, 4]


def test_the_normalised_default_is_the_same_for_every_reader(exported: Path) -> None:
    import inspect

    for reader in (data.InteractionDataset, data.ExplorationDataset, data.load_split):
        assert inspect.signature(reader).parameters["normalised"].default is True, reader
    t = data.load_split(exported, "train")
    assert abs(float(t.action[t.env == 1].double().mean())) < 1e-5


def test_exported_shards_open_as_hugging_face_datasets(exported: Path) -> None:
    import datasets  # Hugging Face datasets, a dev dependency

    card = read_card(exported)
    t = data.load_split(exported, "train", normalised=False)
    shard = exported / card.split("train")["interactions"][0]
    ds = datasets.Dataset.from_file(str(shard))
    assert ds.num_rows == len(t.g0) and set(ds.column_names) == set(
        card.data["shapes"]["interactions"]
    )
    rows = ds.with_format("torch")[:5]
    assert torch.equal(rows["g0"], t.g0[:5]) and torch.equal(rows["force"], t.force[:5])
    assert rows["environment"] == [ENVIRONMENTS[int(c)] for c in t.env[:5]]
    explo = datasets.Dataset.from_file(str(exported / card.split("train")["exploration"]))
    assert torch.equal(explo.with_format("torch")[0]["graphs"], t.explore_graphs[0])
    params = datasets.Dataset.from_file(str(exported / card.split("train")["params"]))
    assert params["sample_id"] == list(t.sample_ids)


def test_the_read_side_loads_no_episode_code() -> None:
    """What the trainer imports to read exports loads neither the episode store nor a writer."""
    import subprocess
    import sys

    code = (
        "import sys, edopipe.datasets.torchdata, edopipe.datasets.card, "
        "edopipe.datasets.splitfile, "
        "edopipe.datasets.provenance, edopipe.io.jsonio, edopipe.store.files\n"
        "print(' '.join(sorted(m for m in sys.modules if m.startswith('edopipe'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    loaded = set(out.stdout.split())
    assert "edopipe.datasets.card" in loaded
    store = {
        "edopipe.io.episodes",
        "edopipe.io.mcapfile",
        "edopipe.io.mcaprecords",
        "edopipe.pipeline.stages.builtin",
    }
    writers = {"edopipe.datasets.exporter", "edopipe.datasets.splitter"}
    assert not loaded & (store | writers | {"edopipe.datasets.versions"})
