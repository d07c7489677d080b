"""edopipe.train: shards verified against the card before training; safe checkpoint errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from edopipe.errors import CorruptFileError
from edopipe.train.loop import train
from edopipe.train.plan import VERIFIED_DIR
from edopipe.train.runs import load_checkpoint
from tests.train.test_train import _Evil, make_clean_export

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_clean_export(tmp_path_factory.mktemp("verify"))


def test_a_flipped_byte_in_a_shard_stops_training(
    export_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cache = tmp_path / "cache"
    monkeypatch.setenv("EDOPIPE_CACHE_DIR", str(cache))
    d = tmp_path / "export"
    shutil.copytree(export_dir, d)
    train(d, tmp_path / "ok", variant="nc", env="bandage", T=2, epochs=1, progress=False)
    markers = list((cache / VERIFIED_DIR).iterdir())
    assert len(markers) == 1  # verified once for this machine
    shard = d / "train" / "interactions-00000.arrow"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0x01  # same size: only the hash tells
    shard.write_bytes(bytes(data))
    with pytest.raises(
        CorruptFileError,
        match=r"is not a complete, unchanged export: train/interactions-00000\.arrow changed "
        r"\(its SHA-256 differs\)\. Run `edopipe verify`",
    ):
        train(d, tmp_path / "bad", variant="nc", env="bandage", T=2, epochs=1, progress=False)
    assert not (tmp_path / "bad" / "run.json").exists()


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_the_checkpoint_error_gives_no_unsafe_advice(tmp_path: Path) -> None:
    path = tmp_path / "evil.pt"
    torch.save({"format": "edopipe.checkpoint", "x": _Evil()}, path)
    with pytest.raises(
        CorruptFileError,
        match=r"evil\.pt is not a readable edopipe checkpoint, .*do not load it any other way",
    ) as info:
        load_checkpoint(path)
    assert "weights_only" not in str(info.value) and "trust the source" not in str(info.value)
