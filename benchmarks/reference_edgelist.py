"""Reference edge-list (gather + index_add_) implementation of EDO-Net's forward module g_θ.

Kept only for the benchmark and the equality test: same modules and parameter names as the
dense :class:`edopipe.model.EdoNet`, so a dense state_dict loads into it unchanged.
"""

from __future__ import annotations

import torch
from torch import Tensor

from edopipe.model import EdoNet, ForwardModule, ModelConfig


class EdgeListForwardModule(ForwardModule):
    """g_θ written the textbook way: batched edge lists, per-edge MLPs, scatter-sum to nodes."""

    def __init__(self, config: ModelConfig, cond_dim: int) -> None:
        super().__init__(config, cond_dim)
        self._batched: dict[tuple[int, torch.device], list[tuple[Tensor, Tensor]]] = {}

    def _edges(self, b: int, device: torch.device) -> list[tuple[Tensor, Tensor]]:
        # Collated once per batch size, as a data loader would, so it is not timed per step.
        key = (b, device)
        if key not in self._batched:
            v = self.neighbours.nodes
            offsets = torch.arange(b, device=device).unsqueeze(1) * v
            out = []
            for order in (1, 2):
                recv, send = (t.to(device) for t in self.neighbours.edges(order))
                out.append(((recv + offsets).reshape(-1), (send + offsets).reshape(-1)))
            self._batched[key] = out
        return self._batched[key]

    def forward(self, pos: Tensor, action: Tensor, z: Tensor | None) -> Tensor:
        """(B, V, 3) positions, (B, A) action, (B, cond) condition or None -> δG (B, V, 3)."""
        b, v, _ = pos.shape
        x = pos.reshape(b * v, -1)
        cond = action if z is None else torch.cat([z, action], dim=-1)
        edges = self._edges(b, pos.device)
        feats = []
        for recv, send in edges:
            rel = x[send] - x[recv]
            dist = torch.linalg.vector_norm(rel, dim=-1, keepdim=True)
            feats.append(self.edge_encoder(torch.cat([rel, dist, cond[recv // v]], dim=-1)))
        h = self.node_encoder(x)
        messages = (self.message_hop1, self.message_hop2)
        for _ in range(self.steps):
            aggs = []
            for (recv, send), e, psi in zip(edges, feats, messages, strict=True):
                msg = psi(torch.cat([h[recv], h[send], e], dim=-1))
                aggs.append(torch.zeros_like(h).index_add_(0, recv, msg))
            update = self.update(torch.cat(aggs, dim=-1))
            h = h + update if self.residual else update
        return self.decoder(h).view(b, v, -1)


class EdgeListEdoNet(EdoNet):
    """EdoNet whose forward module is the edge-list reference; everything else is shared code."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config)
        self.dynamics = EdgeListForwardModule(config, cond_dim=self.dynamics.cond_dim)

    @classmethod
    def from_dense(cls, model: EdoNet) -> EdgeListEdoNet:
        """A reference model with a copy of the dense model's parameters."""
        ref = cls(model.config)
        ref.load_state_dict(model.state_dict())
        p = next(model.parameters())
        return ref.to(device=p.device, dtype=p.dtype)
