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
from edopipe.model.config import FORWARD_VARIANTS, INVERSE_VARIANTS, ModelConfig, Variant
from edopipe.model.grid import GridNeighbours, grid_neighbours
from edopipe.model.kernels import edge_kernels, usable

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


class AdaptationModule(nn.Module):
    """f_φ: node encoder over (positions, force), attention pooling over nodes, RNN from z0."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.force_dim = config.force_dim
        self.node_encoder = MLP(NODE_DIM + config.force_dim, config.hidden, config.p)
        self.attention = nn.Linear(config.p, 1)
        self.rnn = nn.RNN(config.p, config.p, num_layers=1, nonlinearity="tanh", batch_first=True)
        self.z0 = nn.Parameter(torch.zeros(config.p))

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

        Runs :class:`_AdaptationFn` (hand-written backward) unless a gradient for the
        observations is asked for, which only :meth:`forward_autograd` provides.
        """
        if torch.is_grad_enabled() and (obs_graphs.requires_grad or obs_forces.requires_grad):
            return self.forward_autograd(obs_graphs, obs_forces)
        fc1, fc2, att, rnn = self.node_encoder.fc1, self.node_encoder.fc2, self.attention, self.rnn
        weights = (
            *(fc1.weight, fc1.bias, fc2.weight, fc2.bias, att.weight, att.bias),
            *(rnn.weight_ih_l0, rnn.bias_ih_l0, rnn.weight_hh_l0, rnn.bias_hh_l0, self.z0),
        )
        z: Tensor = _AdaptationFn.apply(obs_graphs, obs_forces, *weights)
        return z

    def forward_autograd(self, obs_graphs: Tensor, obs_forces: Tensor) -> Tensor:
        """:meth:`forward` through autograd and ``nn.RNN``: the readable reference."""
        z_hat, _ = self.pool(obs_graphs, obs_forces)
        h0 = self.z0.expand(1, z_hat.shape[0], -1).contiguous()
        _, h_last = self.rnn(z_hat, h0)
        return h_last[-1]


def _adapt_forward(
    graphs: Tensor, forces: Tensor, w: tuple[Tensor, ...]
) -> tuple[Tensor, tuple[Tensor, ...]]:
    """f_φ without autograd: z (B, p) and what :func:`_adapt_backward` needs."""
    w1, b1, w2, b2, wa, ba, w_ih, b_ih, w_hh, b_hh, z0 = w
    b, t, v, _ = graphs.shape
    h_dim = w1.shape[0]
    pre = torch.matmul(graphs, w1[:, :NODE_DIM].T)  # (B, T, V, H)
    act = pre.add_(torch.addmm(b1, forces.reshape(b * t, -1), w1[:, NODE_DIM:].T).view(b, t, 1, -1))
    act = act.relu_().view(b * t, v, h_dim)
    w_att = wa @ w2  # (1, H): the attention logit a·(W2 act + b2) + c, folded
    logits = torch.matmul(act, w_att.T).view(b * t, v) + (wa @ b2 + ba)
    alpha = torch.softmax(logits, dim=-1)
    pooled = torch.bmm(alpha.unsqueeze(1), act).view(b * t, h_dim)
    z_hat = torch.addmm(b2, pooled, w2.T)  # (B * T, p)
    # The RNN input term for all steps at once; only the recurrence is sequential.
    x_in = torch.addmm(b_ih + b_hh, z_hat, w_ih.T).view(b, t, -1).transpose(0, 1).contiguous()
    hs = [z0.expand(b, -1)]
    for i in range(t):
        hs.append(torch.addmm(x_in[i], hs[-1], w_hh.T).tanh_())
    return hs[-1], (graphs, forces, act, alpha, pooled, z_hat, torch.stack(hs))


def _adapt_backward(
    grad_z: Tensor, saved: tuple[Tensor, ...], w: tuple[Tensor, ...]
) -> tuple[Tensor, ...]:
    """The chain rule through :func:`_adapt_forward`, for every parameter."""
    _, _, w2, b2, wa, _, w_ih, _, w_hh, _, _ = w
    graphs, forces, act, alpha, pooled, z_hat, hs = saved  # hs (T + 1, B, p), hs[0] = z0
    b, t = graphs.shape[:2]
    d_pre = torch.empty(t, b, hs.shape[2], dtype=grad_z.dtype, device=grad_z.device)
    tanh_grad = 1 - hs[1:].square()  # d tanh = 1 - tanh², for every step at once
    dh = grad_z
    for i in reversed(range(t)):
        torch.mul(dh, tanh_grad[i], out=d_pre[i])
        dh = d_pre[i] @ w_hh
    g_w_hh = d_pre.view(t * b, -1).T @ hs[:t].reshape(t * b, -1)
    d_pre2 = d_pre.transpose(0, 1).reshape(b * t, -1)  # rows (b, t), as z_hat
    g_b = d_pre2.sum(0)
    g_w_ih = d_pre2.T @ z_hat
    d_zhat = d_pre2 @ w_ih  # (B * T, p)
    g_w2 = d_zhat.T @ pooled
    g_b2 = d_zhat.sum(0)
    d_pooled = d_zhat @ w2  # (B * T, H)
    # pooled = Σ_v α_v act_v and α = softmax(logits)
    d_alpha = torch.bmm(act, d_pooled.unsqueeze(2)).squeeze(2)  # (B * T, V)
    d_logits = alpha * (d_alpha - (alpha * d_alpha).sum(1, keepdim=True))
    w_att = wa @ w2
    d_act = torch.baddbmm(d_logits.unsqueeze(2) * w_att, alpha.unsqueeze(2), d_pooled.unsqueeze(1))
    g_watt = d_logits.view(1, -1) @ act.view(-1, act.shape[2])  # (1, H)
    g_c = d_logits.sum()
    g_wa = g_watt @ w2.T + g_c * b2.unsqueeze(0)
    g_w2 = g_w2 + wa.T @ g_watt
    g_b2 = g_b2 + g_c * wa.squeeze(0)
    d_act = _relu_backward(d_act, act).view(b, t, act.shape[1], -1)
    d_force = d_act.sum(2).view(b * t, -1)  # (B * T, H)
    g_w1 = torch.cat(
        [
            (graphs.reshape(-1, NODE_DIM).T @ d_act.reshape(-1, d_act.shape[3])).T,
            d_force.T @ forces.reshape(b * t, -1),
        ],
        dim=1,
    )
    return (
        g_w1, d_force.sum(0), g_w2, g_b2, g_wa, g_c.reshape(1),
        g_w_ih, g_b, g_w_hh, g_b.clone(), dh.sum(0),
    )  # fmt: skip


class _AdaptationFn(torch.autograd.Function):
    """f_φ's forward and its hand-written backward as one autograd node (see _ForwardFn)."""

    @staticmethod
    def forward(ctx: Any, graphs: Tensor, forces: Tensor, *w: Tensor) -> Tensor:  # type: ignore[override]
        """Same result as :meth:`AdaptationModule.forward_autograd`."""
        ctx.weights = w
        kernels = edge_kernels()
        ctx.native = kernels is not None and usable(graphs, forces, w[0])
        # The same operations from C++ (edge_kernels.cpp: adapt_forward) where they apply.
        if kernels is not None and ctx.native:
            z, *native = kernels.adapt_forward(graphs, forces, list(w))
            ctx.saved = (graphs, forces, native)
            return z  # type: ignore[no-any-return]
        z, ctx.saved = _adapt_forward(graphs, forces, w)
        return z

    @staticmethod
    def backward(ctx: Any, grad_z: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        """Gradients for every parameter (none for the observations)."""
        if ctx.native:
            kernels = edge_kernels()
            assert kernels is not None
            graphs, forces, native = ctx.saved
            grads = kernels.adapt_backward(grad_z, graphs, forces, native, list(ctx.weights))
            return (None, None, *grads)
        return (None, None, *_adapt_backward(grad_z, ctx.saved, ctx.weights))


def _edge_sums_torch(
    proj: Tensor, e: Tensor, sender: Tensor, k1: int, b: int
) -> tuple[Tensor, Tensor]:
    """Per-order Σ_s ReLU(sender_s + receiver_v + e_vs) over slot-major edge tensors.

    ``proj`` (V * B, 4H) holds each node's projections [sender 1 | sender 2 | receiver 1 |
    receiver 2]; ``e`` (K, V, B * H) the edge terms of the K = K1 + K2 slots, order-1 slots
    first; ``sender`` the row of each slot's sender in the (4V, B * H) re-layout of ``proj``.
    Returns the activations (K, V, B * H), which the backward keeps, and the sums (V * B, 2H)
    [order 1 | order 2]. The reference of the fused kernel ``edge_sums_forward``, which keeps
    only act > 0 (as uint8).
    """
    vb, h4 = proj.shape
    v, h = vb // b, h4 // 4
    rows = proj.view(v, b, 4, h).permute(2, 0, 1, 3).contiguous().view(4, v, b * h)
    act = rows.view(4 * v, b * h).index_select(0, sender).view_as(e).add_(e)
    act[:k1].add_(rows[2])
    act[k1:].add_(rows[3])
    act.relu_()
    out = proj.new_empty(2, v, b * h)
    torch.sum(act[:k1], 0, out=out[0])
    torch.sum(act[k1:], 0, out=out[1])
    return act, out.view(2, v, b, h).permute(1, 2, 0, 3).reshape(vb, 2 * h)


def _edge_sums_backward_torch(
    grad: Tensor, act: Tensor, sender: Tensor, k1: int, b: int
) -> tuple[Tensor, Tensor]:
    """The gradients for ``e`` and ``proj`` of :func:`_edge_sums_torch` (and of the kernel)."""
    k, v, bh = act.shape
    h = bh // b
    per_order = grad.view(v, b, 2, h).permute(2, 0, 1, 3).reshape(2, v, bh)
    g = torch.empty_like(act)
    mask = torch.ops.aten.threshold_backward.grad_input
    mask(per_order[0].expand(k1, v, bh), act[:k1], 0.0, grad_input=g[:k1])
    mask(per_order[1].expand(k - k1, v, bh), act[k1:], 0.0, grad_input=g[k1:])
    rows = torch.empty(4, v, bh, dtype=g.dtype, device=g.device)
    senders = rows[:2].view(2 * v, bh).zero_()
    senders.index_add_(0, sender, g.view(-1, bh))
    torch.sum(g[:k1], 0, out=rows[2])
    torch.sum(g[k1:], 0, out=rows[3])
    return g, rows.view(4, v, b, h).permute(1, 2, 0, 3).reshape(v * b, 4 * h)


def _relu_backward(grad: Tensor, out: Tensor) -> Tensor:
    return torch.ops.aten.threshold_backward(grad, out, 0.0)  # type: ignore[no-any-return]


def _fm_forward(
    pos: Tensor,
    action: Tensor,
    z: Tensor | None,
    w: tuple[Tensor, ...],
    nbr: Tensor,
    sender: Tensor,
    pad_bias: Tensor,
    degree_rep: Tensor,
    k1: int,
    steps: int,
    residual: bool,
) -> tuple[Tensor, tuple[Any, ...]]:
    """g_θ's forward without autograd: δG and what :func:`_fm_backward` needs."""
    (ne1w, ne1b, ne2w, ne2b, ee1w, ee1b, ee2w, ee2b) = w[:8]
    (p1w1, p1b1, p1w2, p1b2, p2w1, p2b1, p2w2, p2b2) = w[8:16]
    (u1w, u1b, u2w, u2b, d1w, d1b, d2w, d2b) = w[16:]
    b, v, _ = pos.shape
    h_dim, vb = ne1w.shape[0], v * b
    x = pos.transpose(0, 1).reshape(vb, NODE_DIM)
    cond = action if z is None else torch.cat([z, action], dim=-1)
    geo_w, cond_w = ee1w[:, :EDGE_GEO_DIM], ee1w[:, EDGE_GEO_DIM:]
    x3 = x.view(v, b, NODE_DIM)
    rel = (x3.index_select(0, nbr).view(-1, v, b, NODE_DIM) - x3).view(-1, 3)
    geo = torch.cat([rel, torch.linalg.vector_norm(rel, dim=-1, keepdim=True)], dim=-1)
    a_e = torch.mm(geo, geo_w.T).view(-1, b, h_dim)
    a_e = a_e.add_(torch.addmm(ee1b, cond, cond_w.T)).relu_().view(-1, h_dim)
    r1, s1, c1 = p1w1[:, :h_dim], p1w1[:, h_dim : 2 * h_dim], p1w1[:, 2 * h_dim :]
    r2, s2, c2 = p2w1[:, :h_dim], p2w1[:, h_dim : 2 * h_dim], p2w1[:, 2 * h_dim :]
    me = (c1 @ ee2w, c2 @ ee2w)
    n1 = k1 * vb
    e = torch.empty_like(a_e)
    torch.addmm(torch.addmv(p1b1, c1, ee2b), a_e[:n1], me[0].T, out=e[:n1])
    torch.addmm(torch.addmv(p2b1, c2, ee2b), a_e[n1:], me[1].T, out=e[n1:])
    e3 = e.view(-1, v, b * h_dim).add_(pad_bias)
    w_nodes_t = torch.cat([s1, s2, r1, r2]).T  # (H, 4H)
    w_agg_t = torch.cat([u1w[:, :h_dim] @ p1w2, u1w[:, h_dim:] @ p2w2], 1).T  # (2H, H)
    dm = degree_rep * torch.cat([p1b2, p2b2])  # (V, 2H)
    b_node = torch.addmm(u1b, dm, u1w.T)
    b_rows = b_node.unsqueeze(1).expand(v, b, h_dim).reshape(vb, h_dim)
    u2w_t = u2w.T
    a_n = torch.addmm(ne1b, x, ne1w.T).relu_()
    h = torch.addmm(ne2b, a_n, ne2w.T)
    hs, acts, sums, qs = [], [], [], []
    for _ in range(steps):
        act, s = _edge_sums_torch(torch.mm(h, w_nodes_t), e3, sender, k1, b)
        q = torch.addmm(b_rows, s, w_agg_t).relu_()
        update = torch.addmm(u2b, q, u2w_t)
        hs.append(h)
        acts.append(act)
        sums.append(s)
        qs.append(q)
        h = h + update if residual else update
    a_d = torch.addmm(d1b, h, d1w.T).relu_()
    out = torch.addmm(d2b, a_d, d2w.T)
    saved = (x, cond, geo, a_e, me, w_nodes_t, w_agg_t, dm, a_n, hs, acts, sums, qs, h, a_d)
    return out.view(v, b, NODE_DIM).transpose(0, 1), saved


def _fm_backward(
    grad_out: Tensor,
    saved: tuple[Any, ...],
    w: tuple[Tensor, ...],
    sender: Tensor,
    degree_rep: Tensor,
    k1: int,
    steps: int,
    residual: bool,
    z_dim: int,
) -> tuple[Tensor | None, tuple[Tensor, ...]]:
    """The chain rule through :func:`_fm_forward`: gradients for z (when z_dim) and ``w``."""
    (x, cond, geo, a_e, me, w_nodes_t, w_agg_t, dm, a_n, hs, acts, sums, qs, h_last, a_d) = saved
    w_nodes, w_agg = w_nodes_t.T, w_agg_t.T
    (_, _, ne2w, _, ee1w, _, ee2w, ee2b) = w[:8]
    (p1w1, _, p1w2, _, p2w1, _, p2w2, _) = w[8:16]
    (u1w, _, u2w, _, d1w, _, d2w, _) = w[16:]
    b, v = grad_out.shape[0], grad_out.shape[1]
    h_dim, vb = ne2w.shape[0], v * b
    d_out = grad_out.transpose(0, 1).reshape(vb, NODE_DIM)

    g_d2w, g_d2b = d_out.T @ a_d, d_out.sum(0)
    d_pre = _relu_backward(d_out @ d2w, a_d)
    g_d1w, g_d1b = d_pre.T @ h_last, d_pre.sum(0)
    dh = d_pre @ d1w
    g_u2w = torch.zeros_like(u2w)
    g_wagg = w_agg.new_zeros(w_agg.shape)  # (H, 2H)
    g_wnodes = w_nodes.new_zeros(w_nodes.shape)  # (4H, H)
    g_brows = torch.zeros_like(dh)
    g_u2b = torch.zeros_like(dh[0])
    d_e: Tensor | None = None
    for m in reversed(range(steps)):
        g_u2w.addmm_(dh.T, qs[m])
        g_u2b += dh.sum(0)
        dq = _relu_backward(dh @ u2w, qs[m])
        g_wagg.addmm_(dq.T, sums[m])
        g_brows += dq
        g_e, d_proj = _edge_sums_backward_torch(dq @ w_agg, acts[m], sender, k1, b)
        d_e = g_e if d_e is None else d_e.add_(g_e)  # summed over the message-passing steps
        g_wnodes.addmm_(d_proj.T, hs[m])
        dh_prev = d_proj @ w_nodes
        dh = dh.add_(dh_prev) if residual else dh_prev
    assert d_e is not None
    g_ne2w, g_ne2b = dh.T @ a_n, dh.sum(0)
    d_an = _relu_backward(dh @ ne2w, a_n)
    g_ne1w, g_ne1b = d_an.T @ x, d_an.sum(0)

    # The edge terms: e_j = a_e W_j^T + c_j with W_j = C_j ee2w and c_j = b_j + C_j ee2b.
    de = d_e.view(-1, h_dim)
    n1 = k1 * vb
    parts = (slice(0, n1), slice(n1, de.shape[0]))
    g_me = [de[p].T @ a_e[p] for p in parts]
    g_ce = [de[p].sum(0) for p in parts]
    da_e = torch.empty_like(a_e)
    for p, m_j in zip(parts, me, strict=True):
        torch.mm(de[p], m_j, out=da_e[p])
    d_pre_e = _relu_backward(da_e, a_e)
    cond_w = ee1w[:, EDGE_GEO_DIM:]
    d_ct = d_pre_e.view(-1, b, h_dim).sum(0)  # (B, H)
    g_ee1w = torch.cat([(geo.T @ d_pre_e).T, d_ct.T @ cond], 1)  # geo.T @ d: faster in MKL
    g_ee1b = d_ct.sum(0)
    c = (p1w1[:, 2 * h_dim :], p2w1[:, 2 * h_dim :])
    g_c = [torch.addr(g_me[j] @ ee2w.T, g_ce[j], ee2b) for j in range(2)]
    g_ee2w = c[0].T @ g_me[0] + c[1].T @ g_me[1]
    g_ee2b = c[0].T @ g_ce[0] + c[1].T @ g_ce[1]
    g_s1, g_s2, g_r1, g_r2 = g_wnodes.split(h_dim)
    g_p1w1 = torch.cat([g_r1, g_s1, g_c[0]], 1)
    g_p2w1 = torch.cat([g_r2, g_s2, g_c[1]], 1)

    # w_agg = [U_1 W2_1, U_2 W2_2] and b_node = u1b + dm u1w^T with dm = deg * [b2_1, b2_2].
    u_1, u_2 = u1w[:, :h_dim], u1w[:, h_dim:]
    g_wa1, g_wa2 = g_wagg[:, :h_dim], g_wagg[:, h_dim:]
    g_bnode = g_brows.view(v, b, h_dim).sum(1)
    g_u1w = torch.cat([g_wa1 @ p1w2.T, g_wa2 @ p2w2.T], 1).addmm_(g_bnode.T, dm)
    g_u1b = g_bnode.sum(0)
    g_bm = ((g_bnode @ u1w) * degree_rep).sum(0)
    g_p1b2, g_p2b2 = g_bm[:h_dim], g_bm[h_dim:]

    g_z = d_ct @ cond_w[:, :z_dim] if z_dim else None
    grads = (
        g_ne1w, g_ne1b, g_ne2w, g_ne2b, g_ee1w, g_ee1b, g_ee2w, g_ee2b,
        g_p1w1, g_ce[0], u_1.T @ g_wa1, g_p1b2, g_p2w1, g_ce[1], u_2.T @ g_wa2, g_p2b2,
        g_u1w, g_u1b, g_u2w, g_u2b, g_d1w, g_d1b, g_d2w, g_d2b,
    )  # fmt: skip
    return g_z, grads


class _ForwardFn(torch.autograd.Function):
    """g_θ's forward and its hand-written backward, as one autograd node.

    At batch 8 a training step is bounded by the number of tensor operations, not arithmetic:
    recorded by autograd, g_θ is about 150 graph nodes and 1,200 kernel calls per step. Here
    the forward runs without recording and the backward is the chain rule written out, about a
    fifth of the calls; the gradients equal autograd's through
    :meth:`ForwardModule.forward_autograd` (tested to float32 rounding). For float32 CPU tensors
    both passes run as the same calls from C++ (:mod:`edopipe.model.kernels`), where each call
    costs a fraction of its Python overhead.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, fm: ForwardModule, pos: Tensor, action: Tensor, z: Tensor | None, *w: Tensor
    ) -> Tensor:
        """Same result as :meth:`ForwardModule.forward_autograd`; ``w`` are g_θ's parameters."""
        ctx.fm, ctx.weights, ctx.has_z = fm, w, z is not None
        kernels = edge_kernels()
        ctx.native = kernels is not None and usable(pos, action, w[0], *(() if z is None else (z,)))
        # The same operations from C++ (edge_kernels.cpp: fm_forward) where they apply.
        if kernels is not None and ctx.native:
            out, *ctx.saved = kernels.fm_forward(
                pos,
                action,
                z,
                list(w),
                fm.table("nbr"),
                fm.table("pad_bias"),
                fm.table("degree_rep"),
                fm.k1,
                fm.steps,
                fm.residual,
            )
            return out  # type: ignore[no-any-return]
        out, ctx.saved = _fm_forward(
            pos,
            action,
            z,
            w,
            fm.table("nbr"),
            fm.table("sender"),
            fm.table("pad_bias"),
            fm.table("degree_rep"),
            fm.k1,
            fm.steps,
            fm.residual,
        )
        return out

    @staticmethod
    def backward(ctx: Any, grad_out: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        """The chain rule through :meth:`forward`, for z and every parameter."""
        fm: ForwardModule = ctx.fm
        z_dim = fm.cond_dim if ctx.has_z and ctx.needs_input_grad[3] else 0
        if ctx.native:
            kernels = edge_kernels()
            assert kernels is not None
            g_z, *native = kernels.fm_backward(
                grad_out,
                ctx.saved,
                list(ctx.weights),
                fm.table("nbr"),
                fm.table("degree_rep"),
                fm.k1,
                fm.steps,
                fm.residual,
                z_dim,
            )
            return (None, None, None, g_z, *native)
        g_z, grads = _fm_backward(
            grad_out,
            ctx.saved,
            ctx.weights,
            fm.table("sender"),
            fm.table("degree_rep"),
            fm.k1,
            fm.steps,
            fm.residual,
            z_dim,
        )
        return (None, None, None, g_z, *grads)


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
        # The linear layers in parameter order, the order _ForwardFn takes its weights in.
        mlps = (
            self.node_encoder,
            self.edge_encoder,
            self.message_hop1,
            self.message_hop2,
            self.update,
            self.decoder,
        )
        self._linears: tuple[nn.Linear, ...] = tuple(lin for m in mlps for lin in (m.fc1, m.fc2))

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

        Runs :class:`_ForwardFn` (hand-written backward) unless a gradient for the positions
        or the action is asked for, which only :meth:`forward_autograd` provides.
        """
        if torch.is_grad_enabled() and (pos.requires_grad or action.requires_grad):
            return self.forward_autograd(pos, action, z)
        params = [p for m in self._linears for p in (m.weight, m.bias)]
        out: Tensor = _ForwardFn.apply(self, pos, action, z, *params)
        return out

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
    """Inverse dynamics â = mean_v Linear([MLP(G0_v, Gt_v), MLP(c)]), c = z or the parameters.

    EDO, EDO1 and OS take z from their own f_φ (load it from the trained forward model and
    freeze it, as in the paper); OI encodes the ground-truth parameters; NC has no condition.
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
        self.node_encoder = MLP(2 * NODE_DIM, h, h)
        cond_in = config.p if var.uses_observations else config.param_dim
        self.cond_encoder = MLP(cond_in, h, h) if var.conditioned else None
        self.projection = nn.Linear(2 * h if var.conditioned else h, config.action_dim)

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
        nodes = self.node_encoder(torch.cat([g0, gt], dim=-1))  # (B, V, H)
        z: Tensor | None = None
        if self.cond_encoder is not None:
            if cfg.variant.uses_observations:
                z = self._observation_z(obs_graphs, obs_forces, b)
                c = self.cond_encoder(z)
            else:
                c = self.cond_encoder(self._check_params(params, b))
            nodes = torch.cat([nodes, c.unsqueeze(1).expand(-1, nodes.shape[1], -1)], dim=-1)
        return InverseOutput(action=self.projection(nodes).mean(dim=1), z=z)


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    """Number of scalar parameters of a module (only those with requires_grad if asked)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)
