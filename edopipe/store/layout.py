"""The store's layout: ``<store>/<stage>/<version-id>/``, pipeline refs in ``refs/``, and the
folders a run is still writing (``.<version>.partial-<pid>``) or replacing
(``.<version>.old-<pid>``); names that may become one file name in it."""

from __future__ import annotations

import os
import re
import shutil
from collections.abc import Collection
from pathlib import Path
from typing import Any

from edopipe.errors import ConfigError
from edopipe.io.atomic import pid_alive

REFS_DIR = "refs"


# A pipeline's name and its stage ids become file names (refs/<name>.json): one path component.
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._\-]{0,127}")


def is_safe_name(value: Any) -> bool:
    """Whether ``value`` is safe as one file name in a store: 1-128 letters, digits, '.', '_'
    or '-', starting with a letter or digit, with no '/' and no '..'."""
    return isinstance(value, str) and bool(_NAME.fullmatch(value)) and ".." not in value


def safe_name(value: Any, what: str, where: str) -> str:
    """``value`` when it is safe as one file name; else a ConfigError starting with ``where``."""
    if not is_safe_name(value):
        raise ConfigError(
            f"{where}: the {what} {value!r} is not allowed; use 1-128 letters, digits, '.', '_' "
            "or '-', starting with a letter or digit, with no '/' and no '..' (it names a file "
            "in the store)."
        )
    return value


def clear_partials(store: Path, keep: Collection[str] = ()) -> list[str]:
    """Remove the leftovers of dead writers in every stage folder of ``store``; a stage named
    in ``keep`` keeps its unfinished outputs (``.partial-``), which it resumes from."""
    cleared: list[str] = []
    if not store.is_dir():
        return cleared
    for stage_dir in sorted(p for p in store.iterdir() if p.is_dir()):
        for p in sorted(stage_dir.iterdir()):
            m = _LEFTOVER.fullmatch(p.name)
            # Only a leftover whose owner is provably gone: a live owner is still writing it.
            if m and int(m["pid"]) != os.getpid() and not pid_alive(int(m["pid"])):
                if stage_dir.name in keep and ".partial-" in p.name:
                    continue
                shutil.rmtree(p, ignore_errors=True)
                cleared.append(f"{stage_dir.name}/{p.name}")
    return cleared


def resumable_partial(stage_dir: Path, version: str) -> Path | None:
    """The newest unfinished output of ``version`` a dead writer left in ``stage_dir``
    (``.<version>.partial-<pid>``), for a resumable stage to go on from; None if none."""
    found = []
    for p in stage_dir.glob(f".{version}.partial-*") if stage_dir.is_dir() else ():
        m = _LEFTOVER.fullmatch(p.name)
        if m and p.is_dir() and int(m["pid"]) != os.getpid() and not pid_alive(int(m["pid"])):
            found.append((p.stat().st_mtime_ns, p.name, p))
    return max(found)[2] if found else None


_LEFTOVER = re.compile(r"\..+\.(?:partial|old)-(?P<pid>[0-9]{1,10})")


def leftover_owner(name: str) -> int | None:
    """The pid that writes the store folder ``name`` (``.<version>.partial-<pid>`` or
    ``.<version>.old-<pid>``); None when it is no such folder."""
    m = _LEFTOVER.fullmatch(name)
    return int(m["pid"]) if m else None
