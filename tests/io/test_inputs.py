"""The one rule for which episode files a stage or command reads."""

from __future__ import annotations

from pathlib import Path

import pytest

from edopipe.errors import InputError
from edopipe.io.inputs import episode_files, episode_inputs, is_episode_file


def _touch(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"")
    return path


def test_folders_expand_to_their_own_episodes_files_stay_and_nothing_repeats(
    tmp_path: Path,
) -> None:
    a = _touch(tmp_path / "eps" / "b.pull.mcap")
    b = _touch(tmp_path / "eps" / "a.lift.mcap")
    _touch(tmp_path / "eps" / ".a.lift.mcap.partial-1.mcap")  # a partial write
    _touch(tmp_path / "eps" / "notes.txt")
    _touch(tmp_path / "eps" / "deeper" / "c.pull.mcap")  # not searched
    other = _touch(tmp_path / "other" / "a.lift.mcap")
    got = episode_inputs([tmp_path / "eps", a, other])
    assert got == [b, other, a]


def test_a_missing_path_a_foreign_file_and_an_empty_selection_are_refused(
    tmp_path: Path,
) -> None:
    with pytest.raises(InputError, match=r"nope does not exist; give episode files"):
        episode_inputs([tmp_path / "nope"])
    with pytest.raises(InputError, match=r"x\.json is not an episode \(\.mcap\)"):
        episode_inputs([_touch(tmp_path / "x.json")])
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match=r"No episodes \(\.mcap\) found in .*empty"):
        episode_inputs([tmp_path / "empty"])


def test_upstream_files_are_filtered_by_the_same_name_rule(tmp_path: Path) -> None:
    files = [tmp_path / n for n in ("b.mcap", "split.json", ".a.mcap", "a.mcap", "x.mcap.sha256")]
    assert episode_files(files) == [tmp_path / "a.mcap", tmp_path / "b.mcap"]
    folder = tmp_path / "sources"  # a folder a pipeline names as sources: its episodes
    for name in ("c.mcap", ".d.mcap", "c.mcap.sha256"):
        _touch(folder / name)
    assert episode_files([folder, *files[:1]]) == [tmp_path / "b.mcap", folder / "c.mcap"]
    assert is_episode_file(Path("t01.bandage.mcap"))
    assert not is_episode_file(Path(".t01.bandage.mcap"))
