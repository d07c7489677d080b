"""EDO-Net (adaptation module f_φ and forward module g_θ), its baselines and the inverse model.

One implementation with switches (:class:`~edopipe.model.config.Variant`), written as dense
batched tensor operations over the fixed grid: neighbours are gathered through padded (V, K)
index tables, never through edge lists and scatter.

Shapes: B batch, T exploratory observations, V = rows * cols nodes (row-major), H hidden,
p size of z, F force features, P ground-truth parameters, A action size.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from edopipe.errors import UsageError
from edopipe.model.config import (
    FORWARD_VARIANTS,
    INVERSE_VARIANTS,
    ModelConfig,
    ObservationScale,
    Variant,
)
from edopipe.model.grid import GridNeighbours, grid_neighbours
from edopipe.model.kernels import edge_kernels, native

NODE_DIM = 3  # node features: 3D position
EDGE_GEO_DIM = 4  # relative position (3) and distance (1) of the two nodes of an edge


class MLP(nn.Module):
    """Two linear layers with one hidden ReLU layer: the paper's 'MLP with one hidden layer'."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden)
        self.fc2 = nn.Linear(hidden, out_dim)

    def forward(self, x: Tensor) -> Tensor:
        """(..., in_dim) -> (..., out_dim)."""
        return self.fc2(F.relu(self.fc1(x)))


class ForwardOutput(NamedTuple):
    """What :class:`EdoNet` returns."""

    delta: Tensor  # (B, V, 3) predicted displacement δG
    z: Tensor | None  # (B, p) the condition, None for NC
    params_pred: Tensor | None  # (B, P) OS only: the auxiliary prediction of the parameters


class InverseOutput(NamedTuple):
    """What :class:`InverseModel` returns."""

    action: Tensor  # (B, A) predicted action
    z: Tensor | None  # (B, p) z from f_φ for EDO, EDO1 and OS; None otherwise


# The smallest per-node std of the observed positions, in the export's normalised units (1 is
# an axis' spread over every node): a node that hardly moves (a jaw node) is not blown up.
MIN_NODE_STD = 1e-2


class AdaptationModule(nn.Module):
    """f_φ: node encoder over (positions, force), attention pooling over nodes, RNN from z0.

    Two input switches of :class:`ModelConfig`: with ``explore_scale`` per-node, the observed
    positions are first standardised by each node's mean and std (buffers ``node_mean`` and
    ``node_std``, (V, 3), set once from the train split by :meth:`set_node_statistics` and
    saved with the weights); without ``explore_forces``, the observed wrenches are replaced by
    zeros, so z is a function of the graphs alone (the force weights of the node encoder then
    receive no gradient).
    """

    node_mean: Tensor | None
    node_std: Tensor | None

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.force_dim = config.force_dim
        self.use_forces = config.explore_forces
        self.per_node = config.explore_scale is ObservationScale.PER_NODE
        self.node_encoder = MLP(NODE_DIM + config.force_dim, config.hidden, config.p)
        self.attention = nn.Linear(config.p, 1)
        self.rnn = nn.RNN(config.p, config.p, num_layers=1, nonlinearity="tanh", batch_first=True)
        self.z0 = nn.Parameter(torch.zeros(config.p))
        # None buffers (not in the state dict) unless the positions are standardised per node
        shape = (config.nodes, NODE_DIM)
        self.register_buffer("node_mean", torch.zeros(shape) if self.per_node else None)
        self.register_buffer("node_std", torch.ones(shape) if self.per_node else None)

    @torch.no_grad()
    def set_node_statistics(self, obs_graphs: Tensor) -> None:
        """Each node's mean and std over ``obs_graphs`` (S, L, V, 3), the train split's
        observations; the std is floored at :data:`MIN_NODE_STD`. Does nothing unless the
        module standardises per node."""
        if self.node_mean is None or self.node_std is None:
            return
        flat = obs_graphs.reshape(-1, *obs_graphs.shape[-2:]).to(torch.float64)
        if flat.shape[0] < 2 or flat.shape[1:] != self.node_mean.shape:
            raise UsageError(
                f"Per-node statistics need at least two observed graphs of "
                f"{tuple(self.node_mean.shape)}, not {tuple(obs_graphs.shape)}."
            )
        self.node_mean.copy_(flat.mean(0))
        self.node_std.copy_(flat.std(0, unbiased=False).clamp_min(MIN_NODE_STD))

    def _inputs(self, obs_graphs: Tensor, obs_forces: Tensor) -> tuple[Tensor, Tensor]:
        """The observations as the encoder reads them, by the input switches."""
        if self.node_mean is not None and self.node_std is not None:
            obs_graphs = ((obs_graphs - self.node_mean) / self.node_std).contiguous()
        if not self.use_forces:
            obs_forces = torch.zeros_like(obs_forces)
        return obs_graphs, obs_forces

    def _hidden(self, obs_graphs: Tensor, obs_forces: Tensor) -> Tensor:
        # fc1 over [position, force broadcast to nodes], computed as two products so the
        # force is never copied V times: W [x; f] + b = W_x x + (W_f f + b).
        fc1 = self.node_encoder.fc1
        force_term = F.linear(obs_forces, fc1.weight[:, NODE_DIM:], fc1.bias).unsqueeze(2)
        return F.linear(obs_graphs, fc1.weight[:, :NODE_DIM]).add_(force_term).relu_()

    def pool(self, obs_graphs: Tensor, obs_forces: Tensor) -> tuple[Tensor, Tensor]:
        """Per-observation estimates ẑ_t (B, T, p) and attention weights α (B, T, V)."""
        act = self._hidden(obs_graphs, obs_forces)  # (B, T, V, H)
        fc2, att = self.node_encoder.fc2, self.attention
        # o_v = W2 act_v + b2 is affine and Σ_v α_v = 1, so α_v = softmax(a·o_v + c) needs
        # only (a W2) act_v and Σ_v α_v o_v = fc2(Σ_v α_v act_v): fc2 runs once per pooled vector.
        logits = F.linear(act, att.weight @ fc2.weight, att.weight @ fc2.bias + att.bias)
        alpha = torch.softmax(logits.squeeze(-1), dim=-1)
        z_hat = fc2(torch.matmul(alpha.unsqueeze(-2), act).squeeze(-2))
        return z_hat, alpha

    def forward(self, obs_graphs: Tensor, obs_forces: Tensor) -> Tensor:
        """(B, T, V, 3) positions and (B, T, F) forces -> z (B, p), the RNN's last hidden state.

        On float32 CPU tensors the C++ passes run (:class:`_AdaptationFn`); otherwise, and when a
        gradient for the observations is asked for, :meth:`forward_autograd`.
        """
        wants_input_grad = obs_graphs.requires_grad or obs_forces.requires_grad
        obs_graphs, obs_forces = self._inputs(obs_graphs, obs_forces)
        params = dict(self.named_parameters())
        if not (torch.is_grad_enabled() and wants_input_grad) and native(
            obs_graphs, obs_forces, params["z0"]
        ):
            z: Tensor = _AdaptationFn.apply(obs_graphs, obs_forces, tuple(params), *params.values())
            return z
        return self._recur(obs_graphs, obs_forces)

    def forward_autograd(self, obs_graphs: Tensor, obs_forces: Tensor) -> Tensor:
        """:meth:`forward` through autograd and ``nn.RNN``: the readable reference."""
        return self._recur(*self._inputs(obs_graphs, obs_forces))

    def _recur(self, obs_graphs: Tensor, obs_forces: Tensor) -> Tensor:
        z_hat, _ = self.pool(obs_graphs, obs_forces)
        h0 = self.z0.expand(1, z_hat.shape[0], -1).contiguous()
        _, h_last = self.rnn(z_hat, h0)
        return h_last[-1]


class _AdaptationFn(torch.autograd.Function):
    """f_φ's forward and its hand-written backward from C++ (``edge_kernels.cpp``: adapt_forward,
    adapt_backward) as one autograd node; the weights go by name, as ``named_parameters()``."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, graphs: Tensor, forces: Tensor, names: tuple[str, ...], *w: Tensor
    ) -> Tensor:
        """Same result as :meth:`AdaptationModule.forward_autograd`."""
        kernels = edge_kernels()
        assert kernels is not None
        ctx.names, ctx.weights = names, dict(zip(names, w, strict=True))
        z, *saved = kernels.adapt_forward(graphs, forces, ctx.weights)
        ctx.saved = (graphs, forces, saved)
        return z  # type: ignore[no-any-return]

    @staticmethod
    def backward(ctx: Any, grad_z: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        """Gradients for every parameter (none for the observations)."""
        kernels = edge_kernels()
        assert kernels is not None
        graphs, forces, saved = ctx.saved
        grads = kernels.adapt_backward(grad_z, graphs, forces, saved, ctx.weights)
        return (None, None, None, *(grads[n] for n in ctx.names))


class _ForwardFn(torch.autograd.Function):
    """g_θ's forward and its hand-written backward from C++, as one autograd node.

    At batch 8 a training step is bounded by the number of tensor operations, not arithmetic:
    recorded by autograd, g_θ is about 150 graph nodes and 1,200 kernel calls per step. Here
    the forward runs from C++ without recording, the backward is the chain rule written out
    (``edge_kernels.cpp``: fm_forward, fm_backward) and the message-passing edge block is fused
    into one pass per direction; the gradients equal autograd's through
    :meth:`ForwardModule.forward_autograd` (tested to float32 rounding). The weights go by name,
    as ``named_parameters()``.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        fm: ForwardModule,
        pos: Tensor,
        action: Tensor,
        z: Tensor | None,
        names: tuple[str, ...],
        *w: Tensor,
    ) -> Tensor:
        """Same result as :meth:`ForwardModule.forward_autograd`."""
        kernels = edge_kernels()
        assert kernels is not None
        ctx.fm, ctx.has_z = fm, z is not None
        ctx.names, ctx.weights = names, dict(zip(names, w, strict=True))
        out, *ctx.saved = kernels.fm_forward(
            pos,
            action,
            z,
            ctx.weights,
            fm.table("nbr"),
            fm.table("pad_bias"),
            fm.table("degree_rep"),
            fm.k1,
            fm.steps,
            fm.residual,
        )
        return out  # type: ignore[no-any-return]

    @staticmethod
    def backward(ctx: Any, grad_out: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        """The chain rule through :meth:`forward`, for z and every parameter."""
        fm: ForwardModule = ctx.fm
        z_dim = fm.cond_dim if ctx.has_z and ctx.needs_input_grad[3] else 0
        kernels = edge_kernels()
        assert kernels is not None
        grads = kernels.fm_backward(
            grad_out,
            ctx.saved,
            ctx.weights,
            fm.table("nbr"),
            fm.table("degree_rep"),
            fm.k1,
            fm.steps,
            fm.residual,
            z_dim,
        )
        return (None, None, None, grads.get("z"), None, *(grads[n] for n in ctx.names))


class ForwardModule(nn.Module):
    """g_θ: node/edge encoders, M MixHop message-passing steps over 1st and 2nd order, decoder.

    The edge feature of the pair (v, s) is [x_s - x_v, |x_s - x_v|, z, a]; the message is
    Ψ_k([h_v, h_s, e_vs]) with one MLP per order k, summed over the neighbours of that order;
    the update is h_v = Φ([Σ_{N¹} Ψ_1, Σ_{N²} Ψ_2]).
    """

    def __init__(self, config: ModelConfig, cond_dim: int) -> None:
        super().__init__()
        h = config.hidden
        self.hidden = h
        self.steps = config.M
        self.cond_dim = cond_dim
        self.residual = config.residual
        self.node_encoder = MLP(NODE_DIM, h, h)
        self.edge_encoder = MLP(EDGE_GEO_DIM + cond_dim + config.action_dim, h, h)
        self.message_hop1 = MLP(3 * h, h, h)
        self.message_hop2 = MLP(3 * h, h, h)
        self.update = MLP(2 * h, h, h)
        self.decoder = MLP(h, h, NODE_DIM)
        self.neighbours = grid_neighbours(config.rows, config.cols, config.connectivity)
        self._register_tables(self.neighbours)

    def _register_tables(self, nb: GridNeighbours) -> None:
        # Edge slots are slot-major: slot i of every node, for the K1 order-1 slots and then the
        # K2 order-2 slots, each order padded to its largest degree. Padding slots repeat a real
        # neighbour, so their geometry stays non-degenerate, and get a -inf message bias, so
        # their ReLU message is exactly 0 (value and gradient) without a mask pass per step.
        idx, senders, pads = [], [], []
        for order in (1, 2):
            padded, valid = nb.padded(order)  # (V, K) each
            idx.append(padded.T)
            senders.append(padded.T + (order - 1) * nb.nodes)  # its sender row in (4V, B * H)
            pads.append(torch.zeros(valid.T.shape).masked_fill_(~valid.T, -math.inf))
        self.k1 = int(idx[0].shape[0])
        self.register_buffer("nbr", torch.cat(idx).reshape(-1), persistent=False)
        self.register_buffer("sender", torch.cat(senders).reshape(-1), persistent=False)
        self.register_buffer("pad_bias", torch.cat(pads).unsqueeze(-1), persistent=False)
        # (V, 2H): each node's degree of order 1, then of order 2, repeated over the H features.
        degree = torch.tensor([[len(a), len(b)] for a, b in zip(nb.hop1, nb.hop2, strict=True)])
        rep = degree.float().repeat_interleave(self.hidden, dim=1)
        self.register_buffer("degree_rep", rep, persistent=False)

    def forward(self, pos: Tensor, action: Tensor, z: Tensor | None) -> Tensor:
        """(B, V, 3) positions, (B, A) action, (B, cond) condition or None -> δG (B, V, 3).

        On float32 CPU tensors the C++ passes run (:class:`_ForwardFn`); otherwise, and when a
        gradient for the positions or the action is asked for, :meth:`forward_autograd`.
        """
        wants_input_grad = pos.requires_grad or action.requires_grad
        params = dict(self.named_parameters())
        tensors = (pos, action, params["decoder.fc2.bias"], *(() if z is None else (z,)))
        if not (torch.is_grad_enabled() and wants_input_grad) and native(*tensors):
            out: Tensor = _ForwardFn.apply(self, pos, action, z, tuple(params), *params.values())
            return out
        return self.forward_autograd(pos, action, z)

    def table(self, name: str) -> Tensor:
        """A neighbour-table buffer by name, without nn.Module's attribute lookup."""
        t = self._buffers[name]
        assert t is not None
        return t

    def forward_autograd(self, pos: Tensor, action: Tensor, z: Tensor | None) -> Tensor:
        """:meth:`forward` with every operation recorded by autograd: the readable reference.

        Computes exactly the MLPs of the module docstring, but products of consecutive linear
        maps (with no ReLU between them) are multiplied out once per call, so that per step
        only one node-level and no edge-level matrix product remains. Inside, tensors are
        node-major, (V, B, ·) and (K, V, B, ·), so that gathering neighbours and scattering
        their gradients move whole rows of B * H values.
        """
        b, v, _ = pos.shape
        h_dim, k1 = self.hidden, self.k1
        psi = (self.message_hop1, self.message_hop2)
        enc1, enc2 = self.edge_encoder.fc1, self.edge_encoder.fc2
        # Weight blocks, taken with split (one backward op) rather than slicing.
        geo_w, cond_w = enc1.weight.split([EDGE_GEO_DIM, enc1.in_features - EDGE_GEO_DIM], 1)
        recv_1, send_1, edge_1 = psi[0].fc1.weight.split(h_dim, 1)
        recv_2, send_2, edge_2 = psi[1].fc1.weight.split(h_dim, 1)

        x = pos.transpose(0, 1).reshape(v * b, NODE_DIM)  # node-major rows (V * B, 3)
        # The edge encoder's fc1 splits into the per-edge geometry and the per-sample [z, a],
        # which is added by broadcasting instead of being copied to every edge.
        cond = action if z is None else torch.cat([z, action], dim=-1)
        cond_term = F.linear(cond, cond_w, enc1.bias)  # (B, H)
        x3 = x.view(v, b, NODE_DIM)
        rel = (x3.index_select(0, self.get_buffer("nbr")).view(-1, v, b, NODE_DIM) - x3).view(-1, 3)
        geo = torch.cat([rel, torch.linalg.vector_norm(rel, dim=-1, keepdim=True)], dim=-1)
        act = F.linear(geo, geo_w).view(-1, b, h_dim).add_(cond_term).relu_().view(-1, h_dim)
        # Ψ_j's fc1 splits into [h_v | h_s | e]; the e part is constant over the steps and
        # folds with enc2 into one matrix per order.
        n1 = k1 * v * b
        e_parts = [
            torch.addmm(torch.addmv(m.fc1.bias, w_e, enc2.bias), part, (w_e @ enc2.weight).T)
            for part, w_e, m in zip(
                act.split([n1, act.shape[0] - n1]), (edge_1, edge_2), psi, strict=True
            )
        ]
        e = torch.cat(e_parts).view(-1, v, b * h_dim).add_(self.get_buffer("pad_bias"))

        # The [h_v | h_s] parts of both Ψ_j as one (4H, H) node projection
        # [sender 1, sender 2, receiver 1, receiver 2]: computed per node, gathered per edge.
        w_nodes = torch.cat([send_1, send_2, recv_1, recv_2]).T
        # Ψ_j's fc2 commutes with the neighbour sum; folded into Φ's fc1 it leaves a per-node
        # bias deg_j(v) U_j b_j.
        u1 = self.update.fc1
        w_agg = (u1.weight @ torch.block_diag(psi[0].fc2.weight, psi[1].fc2.weight)).T  # (2H, H)
        b_msg = torch.cat([psi[0].fc2.bias, psi[1].fc2.bias])
        b_node = F.linear(self.get_buffer("degree_rep") * b_msg, u1.weight, u1.bias)  # (V, H)
        b_rows = b_node.unsqueeze(1).expand(v, b, h_dim).reshape(v * b, h_dim)

        sender = self.get_buffer("sender")
        h = self.node_encoder(x)  # (V * B, H)
        bh = b * h_dim
        for _ in range(self.steps):
            rows = torch.mm(h, w_nodes).view(v, b, 4, h_dim).permute(2, 0, 1, 3).reshape(4, v, bh)
            pre = rows.reshape(4 * v, bh).index_select(0, sender).view_as(e) + e
            act = torch.cat([pre[:k1] + rows[2], pre[k1:] + rows[3]]).relu()
            per_order = torch.stack([act[:k1].sum(0), act[k1:].sum(0)], dim=1)
            sums = per_order.view(v, 2, b, h_dim).transpose(1, 2).reshape(v * b, 2 * h_dim)
            update = self.update.fc2(torch.addmm(b_rows, sums, w_agg).relu_())
            h = h + update if self.residual else update
        return self.decoder(h).view(v, b, NODE_DIM).transpose(0, 1)


def _check_shape(what: str, t: Tensor, shape: tuple[int | str, ...]) -> None:
    ok = t.dim() == len(shape) and all(
        isinstance(want, str) or got == want for got, want in zip(t.shape, shape, strict=False)
    )
    if not ok:
        want_s = ", ".join(str(s) for s in shape)
        raise UsageError(f"The {what} must have shape ({want_s}); got {tuple(t.shape)}.")


class _Conditioned(nn.Module):
    """Shared condition logic: z from f_φ over observations, from the parameters, or none."""

    config: ModelConfig
    adaptation: AdaptationModule | None

    def _observation_z(
        self, obs_graphs: Tensor | None, obs_forces: Tensor | None, b: int
    ) -> Tensor:
        cfg = self.config
        if obs_graphs is None or obs_forces is None or self.adaptation is None:
            raise UsageError(
                f"The {cfg.variant.value} model needs the exploratory observations "
                "(obs_graphs and obs_forces)."
            )
        _check_shape("observation graphs", obs_graphs, (b, "T", cfg.nodes, NODE_DIM))
        _check_shape("observation forces", obs_forces, (b, obs_graphs.shape[1], cfg.force_dim))
        t = obs_graphs.shape[1]
        if t < 1:
            raise UsageError("At least one exploratory observation is needed; got T = 0.")
        if cfg.variant is Variant.EDO1 and t != 1:
            raise UsageError(
                f"The EDO1 model takes exactly one exploratory observation (T = 1); got T = {t}. "
                "Pass only the first or the last observation."
            )
        return self.adaptation(obs_graphs, obs_forces)

    def _check_params(self, params: Tensor | None, b: int) -> Tensor:
        cfg = self.config
        if params is None:
            raise UsageError(
                f"The {cfg.variant.value} model is conditioned on the ground-truth parameters; "
                "pass params."
            )
        _check_shape("parameters", params, (b, cfg.param_dim))
        return params

    def _check_action(self, action: Tensor, b: int) -> Tensor:
        a = self.config.action_dim
        if action.dim() == 1 and a == 1:
            action = action.unsqueeze(-1)
        _check_shape("action", action, (b, a))
        return action

    def describe(self) -> dict[str, Any]:
        """Sizes of the model for tests and the model card (plain JSON-ready data)."""
        cfg = self.config
        nb = grid_neighbours(cfg.rows, cfg.cols, cfg.connectivity)
        return {
            "model": type(self).__name__,
            "config": cfg.to_dict(),
            "nodes": cfg.nodes,
            "neighbours": {
                "hop1_max": nb.max_degree(1),
                "hop2_max": nb.max_degree(2),
                "edges_hop1": nb.edge_count(1),
                "edges_hop2": nb.edge_count(2),
            },
            "parameters": count_parameters(self),
            "modules": {
                name: count_parameters(m) for name, m in self.named_children() if m is not None
            },
        }


class EdoNet(_Conditioned):
    """Forward dynamics δĜ = g_θ(G, a, z) with z = f_φ(O, z0), switched by the variant.

    EDO, EDO1 and OS take z from f_φ (EDO1 with T = 1); OS also predicts the parameters from z;
    OF encodes the ground-truth parameters into z; NC has no z.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        if config.variant not in FORWARD_VARIANTS:
            names = ", ".join(v.value for v in FORWARD_VARIANTS)
            raise UsageError(
                f"{config.variant.value} is not a forward-model variant; use one of {names}."
            )
        self.config = config
        var, h, p = config.variant, config.hidden, config.p
        self.adaptation = AdaptationModule(config) if var.uses_observations else None
        self.param_encoder = MLP(config.param_dim, h, p) if var is Variant.OF else None
        self.param_head = MLP(p, h, config.param_dim) if var is Variant.OS else None
        self.dynamics = ForwardModule(config, cond_dim=p if var.conditioned else 0)

    def encode(
        self,
        obs_graphs: Tensor | None = None,
        obs_forces: Tensor | None = None,
        params: Tensor | None = None,
        *,
        batch: int | None = None,
    ) -> Tensor | None:
        """The condition z (B, p): f_φ(O, z0), the encoded parameters (OF), or None (NC)."""
        var = self.config.variant
        if var.uses_observations:
            b = batch if batch is not None else (-1 if obs_graphs is None else obs_graphs.shape[0])
            return self._observation_z(obs_graphs, obs_forces, b)
        if var is Variant.OF:
            b = batch if batch is not None else (-1 if params is None else params.shape[0])
            assert self.param_encoder is not None
            return self.param_encoder(self._check_params(params, b))
        return None

    def forward(
        self,
        graph: Tensor,
        action: Tensor,
        *,
        obs_graphs: Tensor | None = None,
        obs_forces: Tensor | None = None,
        params: Tensor | None = None,
    ) -> ForwardOutput:
        """G (B, V, 3), a (B, A) or (B,); O as (B, T, V, 3) and (B, T, F); params (B, P)."""
        cfg = self.config
        _check_shape("graph", graph, ("B", cfg.nodes, NODE_DIM))
        b = graph.shape[0]
        action = self._check_action(action, b)
        z = self.encode(obs_graphs, obs_forces, params, batch=b)
        delta = self.dynamics(graph, action, z)
        params_pred = self.param_head(z) if self.param_head is not None else None
        return ForwardOutput(delta=delta, z=z, params_pred=params_pred)


class InverseModel(_Conditioned):
    """Inverse dynamics â = mean_v Linear(MLP([G0_v, Gt_v, MLP(c)])), c = z or the parameters.

    The encoded condition enters every node's features, before the node MLP's ReLU, so the
    cloth's properties change how each node's displacement maps to the action (as z enters
    g_θ's edge features); a condition appended only to the final sum could shift the action but
    not rescale it by the cloth's stiffness. EDO, EDO1 and OS take z from their own f_φ (load it
    from the trained forward model and freeze it, as in the paper); OI encodes the ground-truth
    parameters; NC has no condition.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        if config.variant not in INVERSE_VARIANTS:
            names = ", ".join(v.value for v in INVERSE_VARIANTS)
            raise UsageError(
                f"{config.variant.value} is not an inverse-model variant; use one of {names}."
            )
        self.config = config
        var, h = config.variant, config.hidden
        self.adaptation = AdaptationModule(config) if var.uses_observations else None
        cond_in = config.p if var.uses_observations else config.param_dim
        self.cond_encoder = MLP(cond_in, h, h) if var.conditioned else None
        self.node_encoder = MLP(2 * NODE_DIM + (h if var.conditioned else 0), h, h)
        self.projection = nn.Linear(h, config.action_dim)

    def forward(
        self,
        g0: Tensor,
        gt: Tensor,
        *,
        obs_graphs: Tensor | None = None,
        obs_forces: Tensor | None = None,
        params: Tensor | None = None,
    ) -> InverseOutput:
        """G0 and Gt (B, V, 3); O as (B, T, V, 3) and (B, T, F); params (B, P) -> â (B, A)."""
        cfg = self.config
        _check_shape("initial graph", g0, ("B", cfg.nodes, NODE_DIM))
        b = g0.shape[0]
        _check_shape("target graph", gt, (b, cfg.nodes, NODE_DIM))
        feats = [g0, gt]
        z: Tensor | None = None
        if self.cond_encoder is not None:
            if cfg.variant.uses_observations:
                z = self._observation_z(obs_graphs, obs_forces, b)
                c = self.cond_encoder(z)
            else:
                c = self.cond_encoder(self._check_params(params, b))
            feats.append(c.unsqueeze(1).expand(-1, g0.shape[1], -1))
        nodes = self.node_encoder(torch.cat(feats, dim=-1))  # (B, V, H)
        return InverseOutput(action=self.projection(nodes).mean(dim=1), z=z)


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    """Number of scalar parameters of a module (only those with requires_grad if asked)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)
