"""The tf tree of an episode: a frame's pose in another through a chain of transform series.

Real rigs publish chains (``base_link -> camera_link -> camera_depth_optical_frame``), not one
transform from the world to every frame. :class:`TransformTree` finds the chain between two
frames (each link may be walked either way) and composes the latest sample of each link at or
before a time, as tf's ``lookupTransform`` does without interpolation. The records only hold
single parent/child series (:class:`~edopipe.core.series.TransformSeries`); the chain search and
the composition are what this module adds.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from edopipe.core.series import TransformSeries
from edopipe.errors import InputError

__all__ = ["TransformTree"]


class TransformTree:
    """Frames linked by transform series; look up a frame's pose in another at a time."""

    def __init__(self, series: Iterable[TransformSeries]) -> None:
        self._links: dict[str, list[tuple[str, TransformSeries, bool]]] = {}
        for s in series:
            self._links.setdefault(s.parent, []).append((s.child, s, False))
            self._links.setdefault(s.child, []).append((s.parent, s, True))

    @property
    def frames(self) -> list[str]:
        """Every frame the tree knows, sorted."""
        return sorted(self._links)

    def listing(self, limit: int = 30) -> str:
        """The frames, for messages."""
        names = self.frames
        if not names:
            return "no frames at all (the recording has no transforms)"
        more = f" and {len(names) - limit} more" if len(names) > limit else ""
        return ", ".join(names[:limit]) + more

    def chain(self, parent: str, child: str) -> list[tuple[TransformSeries, bool]] | None:
        """The links from ``parent`` to ``child`` (each with 'walked backwards'), or None."""
        if parent not in self._links or child not in self._links:
            return None
        if parent == child:
            return []
        back: dict[str, tuple[str, TransformSeries, bool]] = {}
        todo = deque([parent])
        while todo:
            here = todo.popleft()
            for nxt, s, inverse in sorted(self._links[here], key=lambda x: x[0]):
                if nxt in back or nxt == parent:
                    continue
                back[nxt] = (here, s, inverse)
                if nxt == child:
                    out: list[tuple[TransformSeries, bool]] = []
                    node = child
                    while node != parent:
                        prev, link, inv = back[node]
                        out.append((link, inv))
                        node = prev
                    return out[::-1]
                todo.append(nxt)
        return None

    def connected(self, parent: str, child: str) -> bool:
        """Whether a chain links the two frames."""
        return self.chain(parent, child) is not None

    def _chain_or_raise(self, parent: str, child: str) -> list[tuple[TransformSeries, bool]]:
        links = self.chain(parent, child)
        if links is None:
            raise InputError(
                f"No chain of transforms links {parent} to {child}; the frames are: "
                f"{self.listing()}."
            )
        return links

    def matrix(self, parent: str, child: str, t_ns: int) -> NDArray[np.float64]:
        """The 4x4 transform child -> parent at ``t_ns`` (latest sample of each link)."""
        out = np.eye(4)
        for link, inverse in self._chain_or_raise(parent, child):
            m = link.matrix_at(t_ns)
            out = out @ (np.linalg.inv(m) if inverse else m)
        return out

    def pose(
        self, parent: str, child: str, t_ns: int
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(translation (3,), rotation x, y, z, w (4,)) of ``child`` in ``parent`` at ``t_ns``."""
        links = self._chain_or_raise(parent, child)
        if len(links) == 1 and not links[0][1]:
            return links[0][0].at(t_ns)
        m = self.matrix(parent, child, t_ns)
        return m[:3, 3].copy(), Rotation.from_matrix(m[:3, :3]).as_quat()

    def times(self, parent: str, child: str) -> NDArray[np.int64]:
        """Every stamp of the chain's links from the first time all of them have a sample."""
        links = self._chain_or_raise(parent, child)
        if not links:
            return np.zeros(0, np.int64)
        stamps = np.unique(np.concatenate([s.t_ns for s, _ in links]))
        start = max(int(s.t_ns[0]) for s, _ in links)
        return stamps[stamps >= start]
