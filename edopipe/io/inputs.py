"""Which episode files a stage or a command reads: the one rule for turning the paths a user
or an upstream stage gives into episode files, and the one refusal of a bad selection."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from edopipe.errors import InputError
from edopipe.io.episodes import EPISODE_SUFFIX


def is_episode_file(path: Path) -> bool:
    """Whether ``path`` is named as an episode: ``*.mcap``, not hidden (a dot file is a
    partial write or an editor's)."""
    return path.suffix == EPISODE_SUFFIX and not path.name.startswith(".")


def episode_files(paths: Iterable[Path]) -> list[Path]:
    """The episode files among a stage's inputs, sorted; nothing is refused. Upstream files
    also hold split files, cards and manifests; a folder (a pipeline's ``sources`` may name
    one) gives the episodes directly in it."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out += [q for q in p.iterdir() if is_episode_file(q) and q.is_file()]
        elif is_episode_file(p):
            out.append(p)
    return sorted(out)


def episode_inputs(inputs: Iterable[Path]) -> list[Path]:
    """The episode files ``inputs`` name: files as given, folders expanded to the episodes
    directly in them; unique, sorted by file name. InputError for a path that does not exist,
    a file that is not an episode, or a selection with no episode at all."""
    given = [Path(p) for p in inputs]
    out: dict[Path, Path] = {}
    for p in given:
        if p.is_dir():
            for q in sorted(p.iterdir()):
                if is_episode_file(q) and q.is_file():
                    out.setdefault(q.resolve(), q)
        elif p.is_file():
            if p.suffix != EPISODE_SUFFIX:
                raise InputError(f"{p} is not an episode (.mcap); give episode files or folders.")
            out.setdefault(p.resolve(), p)
        else:
            raise InputError(f"{p} does not exist; give episode files or folders of them.")
    if not out:
        shown = ", ".join(map(str, given)) or "the given paths"
        raise InputError(
            f"No episodes (.mcap) found in {shown}; give episode files or folders holding them."
        )
    return sorted(out.values(), key=lambda q: (q.name, str(q)))
