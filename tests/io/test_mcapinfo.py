"""`info` against the stock mcap reader: per-channel counts and first/last log times and rates."""

from __future__ import annotations

from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import IndexType, Writer

from edopipe.core.frames import TransformTree
from edopipe.ingest import IngestOptions, ingest_one
from edopipe.ingest.manifest import load_manifest, lookup
from edopipe.io import episodes
from edopipe.io import mcapinfo as inspect
from edopipe.sim.grid import grid_from_values
from edopipe.sim.run import simulate
from tests.sim.test_run import TINY


def stock(path: Path) -> dict[str, tuple[int, int, int]]:
    """Topic -> (count, first, last log time), as the stock reader's iter_messages sees them."""
    out: dict[str, tuple[int, int, int]] = {}
    with open(path, "rb") as fh:
        for _schema, channel, m in make_reader(fh).iter_messages(log_time_order=False):
            n, first, last = out.get(channel.topic, (0, m.log_time, m.log_time))
            out[channel.topic] = (n + 1, min(first, m.log_time), max(last, m.log_time))
    return out


def shown(path: Path) -> dict[str, tuple[int, int | None, int | None]]:
    return {c.topic: (c.count, c.first_ns, c.last_ns) for c in inspect.info(path).channels}


def check_against_stock(path: Path) -> None:
    truth = stock(path)
    assert shown(path) == truth
    for c in inspect.info(path).channels:
        n, first, last = truth[c.topic]
        want = (n - 1) / ((last - first) / 1e9) if last > first else None
        assert c.rate_hz == (want if want is None else pytest.approx(want))


@pytest.fixture(scope="module")
def lift_episode(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim")
    grid = grid_from_values("tiny", (20.0,), (1.0,), TINY)
    simulate("lift", grid, out, workers=1, executor="serial", seed=7, progress=False, cloud=True)
    return out / "k20.0-b1.0.lift.mcap"


@pytest.fixture(scope="module")
def real_bag(one_textile: Path) -> tuple[Path, Path]:
    """A rosbag2 recording written by rosbags (MCAP storage), and its manifest."""
    return one_textile / "t01-pull", one_textile / "manifest.toml"


def test_info_of_a_simulated_episode_matches_the_stock_reader(lift_episode: Path) -> None:
    check_against_stock(lift_episode)


@pytest.fixture(scope="module")
def real_episode(real_bag: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder, manifest = real_bag
    info = lookup(load_manifest(manifest), folder)
    out = tmp_path_factory.mktemp("episodes")
    return ingest_one(folder, out, info, IngestOptions(sensor=info.sensor))[0]


def test_info_of_a_third_party_bag_and_of_its_episode_match_the_stock_reader(
    real_bag: tuple[Path, Path], real_episode: Path
) -> None:
    (mcap,) = sorted(real_bag[0].glob("*.mcap"))
    check_against_stock(mcap)
    clouds = next(c for c in inspect.info(mcap).channels if c.topic == "/camera/depth/points")
    assert clouds.rate_hz == pytest.approx(10.0, rel=0.05)  # log times jitter by a few ms
    check_against_stock(real_episode)
    cloud = next(c for c in inspect.info(real_episode).channels if c.topic == "/cloud")
    assert cloud.rate_hz == pytest.approx(10.0)  # header stamps, exactly 10 Hz


def test_real_clouds_are_placed_by_the_tf_tree(real_episode: Path) -> None:
    """Foxglove's 3D panel draws a cloud where tf puts its frame: it must reach the world."""
    with episodes.open(real_episode) as ep:
        tree = TransformTree(ep.transforms())
        frames = {c.frame_id for c in ep.clouds()}
        world = ep.meta.config["sensor"]["world_frame"]
    assert frames == {"camera_depth_optical_frame"}
    assert tree.chain(world, "camera_depth_optical_frame")


def test_indexed_times_decompress_no_chunk(
    lift_episode: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    truth = shown(lift_episode)

    def refuse(*_args: object) -> bytes:
        raise AssertionError("info decompressed a chunk")

    monkeypatch.setattr("edopipe.io.mcapfile.decompress_chunk", refuse)
    assert shown(lift_episode) == truth


def _write(path: Path, *, index_types: IndexType, summary: bool = True) -> Path:
    with open(path, "wb") as fh:
        w = Writer(fh, index_types=index_types, chunk_size=64, use_summary_offsets=summary)
        w.start(profile="", library="test")
        a = w.register_channel("/a", "json", w.register_schema("A", "jsonschema", b"{}"))
        b = w.register_channel("/b", "json", w.register_schema("B", "jsonschema", b"{}"))
        for i in range(40):  # /a at 10 Hz from 0.5 s, /b at 4 Hz from 0; chunks mix both
            w.add_message(a, 500_000_000 + i * 100_000_000, b"{}", 0, i)
            if i % 2 == 0:
                w.add_message(b, i * 125_000_000, b"{}", 0, i)
        w.finish()
    return path


@pytest.mark.parametrize("index_types", [IndexType.ALL, IndexType.CHUNK])
def test_chunks_shared_by_channels_or_without_message_indexes(
    tmp_path: Path, index_types: IndexType
) -> None:
    path = _write(tmp_path / "x.mcap", index_types=index_types)
    check_against_stock(path)
    assert shown(path) == {"/a": (40, 500_000_000, 4_400_000_000), "/b": (20, 0, 4_750_000_000)}
    rates = {c.topic: c.rate_hz for c in inspect.info(path).channels}
    assert rates == {"/a": pytest.approx(10.0), "/b": pytest.approx(4.0)}


def test_a_file_cut_before_its_summary_counts_what_remains(tmp_path: Path) -> None:
    whole = _write(tmp_path / "whole.mcap", index_types=IndexType.ALL).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole[: len(whole) // 3])
    fi = inspect.info(cut)
    assert not fi.indexed
    counts = {c.topic: c.count for c in fi.channels}
    assert 0 < counts["/a"] < 40 and counts["/b"] < 20
