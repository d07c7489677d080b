"""edopipe's cache folder on this machine (shard verification markers, the local copies of
stores addressed by URL): ``$EDOPIPE_CACHE_DIR``, else ``$XDG_CACHE_HOME/edopipe``, else
``~/.cache/edopipe``. Nothing in it is data: it can be deleted at any time."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    """edopipe's cache folder on this machine: ``$EDOPIPE_CACHE_DIR``, else the user's cache."""
    given = os.environ.get("EDOPIPE_CACHE_DIR")
    if given:
        return Path(given)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "edopipe"
