"""Ingest orchestration: kinds, episode copies, duplicates, partial failure, salvage, exit codes."""

from __future__ import annotations

from pathlib import Path

import pytest

from edopipe.cli.app import main
from edopipe.errors import InputError
from edopipe.ingest import IngestOptions, SampleInfo, SourceKind, detect, ingest
from edopipe.io import episodes
from edopipe.io.mcapinfo import validate
from tests.conftest import write_episode


def test_detect_kinds(tmp_path: Path, episode: Path) -> None:
    assert detect(episode) is SourceKind.EPISODE
    (tmp_path / "bag").mkdir()
    (tmp_path / "bag" / "metadata.yaml").write_text("x: 1")
    assert detect(tmp_path / "bag") is SourceKind.ROS2_BAG
    (tmp_path / "b.bag").write_bytes(b"#ROSBAG V2.0\n")
    assert detect(tmp_path / "b.bag") is SourceKind.ROS1_BAG
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(InputError, match="is not a recording edopipe reads"):
        detect(tmp_path / "x.txt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="neither a rosbag2 bag"):
        detect(tmp_path / "empty")


def test_episode_is_revalidated_and_copied(episode: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert main(["ingest", str(episode), "--out", str(out)]) == 0
    copy = out / "s001.bandage.mcap"
    assert validate(copy) == []
    with episodes.open(episode) as a, episodes.open(copy) as b:
        assert [t for t in a.topics] == [t for t in b.topics]
        assert a.wrenches()["a"].force.tolist() == b.wrenches()["a"].force.tolist()
        assert b.meta.lineage[-1]["stage"] == "ingest"


def test_bad_source_is_reported_and_others_written(
    episode: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(episode.read_bytes()[:-5000])
    other = write_episode(tmp_path / "src" / "x.mcap", seed=3)
    out = tmp_path / "out"
    rc = main(["ingest", str(bad), str(other), "--out", str(out)])
    assert rc == 1
    err = capsys.readouterr().err
    assert "bad.mcap" in err and "Traceback" not in err
    assert sorted(p.name for p in out.iterdir()) == ["s001.bandage.mcap"]


def test_salvage_exits_3_and_keeps_what_is_intact(episode: Path, tmp_path: Path) -> None:
    data = episode.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    out = tmp_path / "out"
    assert (
        main(["ingest", str(cut), "--sample-id", "s001", "--env", "bandage", "--out", str(out)])
        == 1
    )
    assert not out.exists() or not list(out.glob("*.mcap"))
    rc = main(
        [
            "ingest",
            str(cut),
            "--sample-id",
            "s001",
            "--env",
            "bandage",
            "--salvage",
            "--out",
            str(out),
        ]
    )
    assert rc == 3
    with episodes.open(out / "s001.bandage.mcap") as ep:
        assert len(list(ep.clouds())) >= 1
        assert ep.meta.config["ingest"]["salvaged_losses"]


def test_two_recordings_claiming_one_sample(episode: Path, tmp_path: Path) -> None:
    other = write_episode(tmp_path / "src" / "again.mcap", seed=2)
    report = ingest(
        [episode, other],
        tmp_path / "out",
        infos=lambda s: SampleInfo("s001", "bandage"),
        options=IngestOptions(),
    )
    assert len(report.written) == 1
    assert "both claim sample id 's001'" in report.failed[0][1]


def test_sample_id_cannot_escape_out(episode: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    rc = main(
        ["ingest", str(episode), "--sample-id", "../../evil", "--env", "bandage", "--out", str(out)]
    )
    assert rc == 1
    assert not (tmp_path / "evil.bandage.mcap").exists()


def test_store_is_locked_against_a_concurrent_run(episode: Path, tmp_path: Path) -> None:
    from edopipe.errors import LockedError
    from tests.io.test_atomic import hold

    out = tmp_path / "out"
    holder = hold(out)
    try:
        with pytest.raises(
            LockedError, match=rf"locked by a running edopipe process \(pid {holder.pid}\)"
        ):
            ingest([episode], out, infos=lambda s: SampleInfo("s001"), options=IngestOptions())
    finally:
        holder.kill()
        holder.wait()
    # The holder is dead now: the kernel released its lock and the run goes ahead.
    report = ingest([episode], out, infos=lambda s: SampleInfo("s001"), options=IngestOptions())
    assert report.written and not (out / ".edopipe.lock").exists()


def test_topic_mapping_file(tmp_path: Path) -> None:
    from edopipe.errors import ConfigError
    from edopipe.ingest import load_topic_map

    m = tmp_path / "topics.toml"
    m.write_text('cloud_topic = "/cam/points"\n[wrench_topics]\n"/ft_l/wrench" = "a"\n')
    opts = load_topic_map(m, IngestOptions(wrench_topics={"/ft_r/wrench": "b"}))
    assert opts.cloud_topic == "/cam/points"
    assert opts.wrench_topics == {"/ft_l/wrench": "a", "/ft_r/wrench": "b"}
    m.write_text('cloud = "/x"\n')
    with pytest.raises(ConfigError, match="unknown key\\(s\\) cloud; use cloud_topic"):
        load_topic_map(m)
    m.write_text("cloud_topic = [\n")
    with pytest.raises(ConfigError, match="is not valid TOML"):
        load_topic_map(m)


def test_sample_resolver_names_each_recording(tmp_path: Path, episode: Path) -> None:
    from edopipe.errors import UnsafeNameError, UsageError
    from edopipe.ingest import sample_resolver

    manifest = tmp_path / "manifest.toml"
    manifest.write_text(
        '[[recording]]\nrecording = "bag1"\nsample_id = "t01"\nenvironment = "pull"\n'
        "physical = { elastic_stiffness = 20.0 }\n"
    )
    (tmp_path / "bag1").mkdir()
    (tmp_path / "bag1" / "metadata.yaml").write_text("x: 1")
    by_manifest = sample_resolver(manifest=manifest)(tmp_path / "bag1")
    assert (by_manifest.sample_id, by_manifest.environment) == ("t01", "pull")
    assert by_manifest.physical == {"elastic_stiffness": 20.0}
    given = SampleInfo("t02", "lift")
    assert sample_resolver(sample=given)(tmp_path / "anything") is given
    own = sample_resolver()(episode)  # an episode names its own sample
    assert (own.sample_id, own.environment) == ("s001", "bandage")
    with pytest.raises(UsageError, match=r"bag1: give --sample-id or --manifest"):
        sample_resolver()(tmp_path / "bag1")
    with pytest.raises(UnsafeNameError, match=r"sample id \(--sample-id\) '\.\./x'"):
        sample_resolver(sample=SampleInfo("../x"))
