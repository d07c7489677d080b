"""1st- and 2nd-order neighbour tables of the fixed rows x cols grid (row-major node order)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from edopipe.model.config import Connectivity

_OFFSETS = {
    Connectivity.FOUR: ((-1, 0), (0, -1), (0, 1), (1, 0)),
    Connectivity.EIGHT: ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)),
}


@dataclass(frozen=True)
class GridNeighbours:
    """Per-node sorted neighbour lists: ``hop1`` adjacent nodes, ``hop2`` exactly two hops away."""

    rows: int
    cols: int
    connectivity: Connectivity
    hop1: tuple[tuple[int, ...], ...]
    hop2: tuple[tuple[int, ...], ...]

    @property
    def nodes(self) -> int:
        """Number of nodes."""
        return self.rows * self.cols

    def hop(self, order: int) -> tuple[tuple[int, ...], ...]:
        """Neighbour lists of order 1 or 2."""
        return self.hop1 if order == 1 else self.hop2

    def max_degree(self, order: int) -> int:
        """Largest number of neighbours of that order over all nodes (the padded width K)."""
        return max(len(n) for n in self.hop(order))

    def edge_count(self, order: int) -> int:
        """Number of directed (receiver, sender) pairs of that order."""
        return sum(len(n) for n in self.hop(order))

    def padded(self, order: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(V, K) int64 neighbour indices and (V, K) bool validity mask.

        Padding slots repeat the node's first neighbour (never the node itself), so that the
        relative position and distance of a padded slot stay non-degenerate; the mask zeroes them.
        """
        lists = self.hop(order)
        k = self.max_degree(order)
        idx = torch.tensor([list(n) + [n[0]] * (k - len(n)) for n in lists], dtype=torch.long)
        mask = torch.tensor([[True] * len(n) + [False] * (k - len(n)) for n in lists])
        return idx, mask

    def edges(self, order: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(E,) int64 receiver and sender node indices of the directed pairs of that order."""
        pairs = [(v, s) for v, nbrs in enumerate(self.hop(order)) for s in nbrs]
        t = torch.tensor(pairs, dtype=torch.long).reshape(-1, 2)
        return t[:, 0].contiguous(), t[:, 1].contiguous()


def grid_neighbours(rows: int, cols: int, connectivity: Connectivity) -> GridNeighbours:
    """Neighbour tables of a rows x cols grid; 2nd order = shortest path of exactly 2 edges."""
    offsets = _OFFSETS[connectivity]

    def adjacent(v: int) -> set[int]:
        r, c = divmod(v, cols)
        return {
            (r + dr) * cols + (c + dc)
            for dr, dc in offsets
            if 0 <= r + dr < rows and 0 <= c + dc < cols
        }

    n = rows * cols
    hop1 = [adjacent(v) for v in range(n)]
    hop2 = []
    for v in range(n):
        two = set().union(*(hop1[s] for s in hop1[v])) - hop1[v] - {v}
        hop2.append(two)
    return GridNeighbours(
        rows=rows,
        cols=cols,
        connectivity=connectivity,
        hop1=tuple(tuple(sorted(s)) for s in hop1),
        hop2=tuple(tuple(sorted(s)) for s in hop2),
    )
