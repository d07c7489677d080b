"""Tests of edopipe.model: sizes from the paper, shapes, switches, wiring and the edge-list twin."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from benchmarks.reference_edgelist import EdgeListEdoNet
from edopipe.errors import ConfigError, UsageError
from edopipe.model import (
    FORWARD_VARIANTS,
    INVERSE_VARIANTS,
    MLP,
    Connectivity,
    EdoNet,
    InverseModel,
    ModelConfig,
    ObservationScale,
    Variant,
    count_parameters,
    grid_neighbours,
)

B, T, V = 3, 4, 64


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _inputs(cfg: ModelConfig, b: int = B, t: int = T, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    v = cfg.nodes
    return {
        "graph": torch.randn(b, v, 3, generator=g),
        "action": torch.randn(b, cfg.action_dim, generator=g),
        "obs_graphs": torch.randn(b, t, v, 3, generator=g),
        "obs_forces": torch.randn(b, t, cfg.force_dim, generator=g),
        "params": torch.randn(b, cfg.param_dim, generator=g),
    }


def _forward(model: EdoNet, x: dict[str, torch.Tensor]) -> torch.Tensor:
    return model(
        x["graph"],
        x["action"],
        obs_graphs=x["obs_graphs"],
        obs_forces=x["obs_forces"],
        params=x["params"],
    ).delta


def _mlps(model: nn.Module) -> list[tuple[str, MLP]]:
    return [(n, m) for n, m in model.named_modules() if isinstance(m, MLP)]


# --- sizes from the paper (Sec. V-B) -------------------------------------------------------


def test_module_sizes_match_the_paper() -> None:
    model = EdoNet(ModelConfig())
    ada, dyn = model.adaptation, model.dynamics
    assert ada is not None
    # every MLP has exactly one hidden layer of 32 (two Linear layers, ReLU in between)
    mlps = _mlps(model)
    assert {n for n, _ in mlps} >= {
        "adaptation.node_encoder",
        "dynamics.node_encoder",
        "dynamics.edge_encoder",
        "dynamics.message_hop1",
        "dynamics.message_hop2",
        "dynamics.update",
        "dynamics.decoder",
    }
    for name, mlp in mlps:
        assert [type(c) for c in mlp.children()] == [nn.Linear, nn.Linear], name
        assert mlp.fc1.out_features == 32 and mlp.fc2.in_features == 32, name
    x = torch.randn(5, ada.node_encoder.fc1.in_features)
    mlp = ada.node_encoder
    assert torch.allclose(mlp(x), mlp.fc2(torch.relu(mlp.fc1(x))))
    # adaptation: node encoder -> o_v in R^32, attention a linear 32 -> 1, RNN tanh with p = 32
    assert ada.node_encoder.fc1.in_features == 3 + 12
    assert ada.node_encoder.fc2.out_features == 32
    assert isinstance(ada.attention, nn.Linear)
    assert (ada.attention.in_features, ada.attention.out_features) == (32, 1)
    assert isinstance(ada.rnn, nn.RNN)
    assert ada.rnn.nonlinearity == "tanh"
    assert (ada.rnn.input_size, ada.rnn.hidden_size, ada.rnn.num_layers) == (32, 32, 1)
    assert ada.z0.shape == (32,)
    # forward: M = 4 steps, z and a in the edge features, decoder to a 3D displacement
    assert dyn.steps == 4
    assert dyn.node_encoder.fc1.in_features == 3
    assert dyn.edge_encoder.fc1.in_features == 4 + 32 + 1  # [rel pos, distance, z, a]
    assert dyn.message_hop1.fc1.in_features == 3 * 32  # Ψ(h_v, h_s, e_vs(z))
    assert dyn.update.fc1.in_features == 2 * 32  # Φ([Σ_N1 Ψ_1, Σ_N2 Ψ_2])
    assert dyn.decoder.fc2.out_features == 3
    # no activation modules other than the RNN's tanh: ReLU is functional inside MLP
    kinds = {type(m) for m in model.modules()}
    assert kinds <= {EdoNet, type(ada), type(dyn), MLP, nn.Linear, nn.RNN}


def test_describe_and_count_parameters() -> None:
    model = EdoNet(ModelConfig())
    d = model.describe()
    total = count_parameters(model)
    assert d["parameters"] == total == sum(p.numel() for p in model.parameters())
    assert sum(d["modules"].values()) == total
    assert d["config"]["hidden"] == 32 and d["config"]["p"] == 32 and d["config"]["M"] == 4
    assert d["nodes"] == 64
    assert d["neighbours"] == {"hop1_max": 4, "hop2_max": 8, "edges_hop1": 224, "edges_hop2": 388}
    for p in model.adaptation.parameters():  # type: ignore[union-attr]
        p.requires_grad_(False)
    assert count_parameters(model, trainable_only=True) == d["modules"]["dynamics"]
    inv = InverseModel(ModelConfig(variant=Variant.OI)).describe()
    assert inv["model"] == "InverseModel" and inv["parameters"] == sum(inv["modules"].values())


# --- grid neighbourhoods -------------------------------------------------------------------


@pytest.mark.parametrize("conn", list(Connectivity))
def test_grid_neighbours_are_symmetric_and_second_order_is_exactly_two_hops(
    conn: Connectivity,
) -> None:
    rows, cols = 5, 7
    nb = grid_neighbours(rows, cols, conn)

    def dist(u: int, w: int) -> int:
        (r1, c1), (r2, c2) = divmod(u, cols), divmod(w, cols)
        dr, dc = abs(r1 - r2), abs(c1 - c2)
        return dr + dc if conn is Connectivity.FOUR else max(dr, dc)

    for v in range(rows * cols):
        assert set(nb.hop1[v]) == {w for w in range(rows * cols) if dist(v, w) == 1}
        assert set(nb.hop2[v]) == {w for w in range(rows * cols) if dist(v, w) == 2}
        for order in (1, 2):
            for s in nb.hop(order)[v]:
                assert v in nb.hop(order)[s]
    inner = 2 * cols + 3
    assert len(nb.hop1[inner]) == (4 if conn is Connectivity.FOUR else 8)
    assert len(nb.hop2[inner]) == (8 if conn is Connectivity.FOUR else 16)
    assert len(nb.hop1[0]) == (2 if conn is Connectivity.FOUR else 3)


# --- shapes of every variant ---------------------------------------------------------------


@pytest.mark.parametrize("variant", FORWARD_VARIANTS)
def test_forward_output_shapes(variant: Variant) -> None:
    cfg = ModelConfig(variant=variant)
    x = _inputs(cfg, t=1 if variant is Variant.EDO1 else T)
    out = EdoNet(cfg)(
        x["graph"],
        x["action"].squeeze(-1),  # (B,) is accepted for a scalar action
        obs_graphs=x["obs_graphs"],
        obs_forces=x["obs_forces"],
        params=x["params"],
    )
    assert out.delta.shape == (B, V, 3)
    assert (out.z is None) == (variant is Variant.NC)
    if out.z is not None:
        assert out.z.shape == (B, 32)
    assert (out.params_pred is not None) == (variant is Variant.OS)
    if out.params_pred is not None:
        assert out.params_pred.shape == (B, 2)


@pytest.mark.parametrize("variant", INVERSE_VARIANTS)
def test_inverse_output_shapes(variant: Variant) -> None:
    cfg = ModelConfig(variant=variant, force_dim=6, rows=6, cols=5)
    x = _inputs(cfg, t=1 if variant is Variant.EDO1 else T)
    model = InverseModel(cfg)
    out = model(
        x["graph"],
        x["graph"] + 0.1,
        obs_graphs=x["obs_graphs"],
        obs_forces=x["obs_forces"],
        params=x["params"],
    )
    assert out.action.shape == (B, 1)
    assert (out.z is not None) == variant.uses_observations
    assert (model.adaptation is not None) == variant.uses_observations
    if variant is Variant.OI:
        assert model.cond_encoder is not None and model.cond_encoder.fc1.in_features == 2
    if variant is Variant.NC:
        assert model.cond_encoder is None and model.projection.in_features == 32


def test_other_sizes_are_configurable() -> None:
    cfg = ModelConfig(rows=4, cols=6, force_dim=6, action_dim=2, hidden=16, p=8, M=2)
    x = _inputs(cfg)
    out = EdoNet(cfg)(
        x["graph"], x["action"], obs_graphs=x["obs_graphs"], obs_forces=x["obs_forces"]
    )
    assert out.delta.shape == (B, 24, 3) and out.z is not None and out.z.shape == (B, 8)


# --- the condition switches ----------------------------------------------------------------


def test_nc_does_not_depend_on_observations_and_edo_does() -> None:
    torch.manual_seed(0)
    x = _inputs(ModelConfig())
    y = dict(x, obs_graphs=x["obs_graphs"] * 2 + 1, obs_forces=-x["obs_forces"])
    nc = EdoNet(ModelConfig(variant=Variant.NC))
    assert torch.equal(_forward(nc, x), _forward(nc, y))
    assert torch.equal(_forward(nc, x), nc(x["graph"], x["action"]).delta)
    edo = EdoNet(ModelConfig())
    assert not torch.allclose(_forward(edo, x), _forward(edo, y))
    z1 = edo.encode(x["obs_graphs"], x["obs_forces"])
    z2 = edo.encode(y["obs_graphs"], y["obs_forces"])
    assert z1 is not None and z2 is not None and not torch.allclose(z1, z2)


def test_oracle_forward_depends_on_params_only() -> None:
    torch.manual_seed(0)
    cfg = ModelConfig(variant=Variant.OF)
    x = _inputs(cfg)
    of = EdoNet(cfg)
    other_obs = dict(x, obs_graphs=x["obs_graphs"] + 1)
    assert torch.equal(_forward(of, x), _forward(of, other_obs))
    assert not torch.allclose(_forward(of, x), _forward(of, dict(x, params=x["params"] + 1)))


def test_os_auxiliary_head_trains_the_adaptation_module() -> None:
    cfg = ModelConfig(variant=Variant.OS)
    model = EdoNet(cfg)
    out = model(**_inputs(cfg))
    assert out.params_pred is not None
    out.params_pred.square().sum().backward()
    assert model.adaptation is not None
    assert all(p.grad is not None for p in model.adaptation.parameters())
    assert all(p.grad is None for p in model.dynamics.parameters())


def test_inverse_conditions() -> None:
    torch.manual_seed(0)
    x = _inputs(ModelConfig())
    gt = x["graph"] + 0.1
    moved = dict(x, obs_graphs=x["obs_graphs"] + 1, params=x["params"] + 1)

    def act(model: InverseModel, inp: dict[str, torch.Tensor]) -> torch.Tensor:
        return model(
            inp["graph"],
            gt,
            obs_graphs=inp["obs_graphs"],
            obs_forces=inp["obs_forces"],
            params=inp["params"],
        ).action

    nc, oi = (
        InverseModel(ModelConfig(variant=Variant.NC)),
        InverseModel(ModelConfig(variant=Variant.OI)),
    )
    edo = InverseModel(ModelConfig())
    assert torch.equal(act(nc, x), act(nc, moved))
    assert not torch.allclose(act(oi, x), act(oi, moved))
    assert not torch.allclose(act(edo, x), act(edo, moved))
    with pytest.raises(UsageError, match="pass params"):
        oi(x["graph"], gt)


def test_inverse_z_and_the_graphs_interact_through_the_node_path() -> None:
    # z enters every node's features before the node MLP's ReLU, so how much a change of the
    # condition moves the action depends on the observed graph: the difference of differences
    # a(G1, c1) - a(G1, c2) - a(G2, c1) + a(G2, c2) is zero for a condition that is only added
    # to the final sum, and not here. And the gradient reaches z through the node encoder.
    torch.manual_seed(0)
    cfg = ModelConfig(variant=Variant.OI)
    model = InverseModel(cfg)
    assert model.node_encoder.fc1.in_features == 2 * 3 + cfg.hidden
    x = _inputs(cfg)
    g0, p1 = x["graph"], x["params"]
    p2, g1 = p1 + 1.0, g0 + 0.1
    g2 = g0 + 0.1 + 0.3 * torch.randn_like(g0)
    with torch.no_grad():
        a = {
            (i, j): model(g0, g, params=p).action
            for i, g in ((1, g1), (2, g2))
            for j, p in ((1, p1), (2, p2))
        }
    interaction = a[1, 1] - a[1, 2] - a[2, 1] + a[2, 2]
    assert interaction.abs().max() > 1e-4, interaction  # float32 rounding is ~1e-7
    params = p1.clone().requires_grad_(True)
    model(g0, g1, params=params).action.sum().backward()
    assert params.grad is not None and params.grad.abs().sum() > 0
    assert model.node_encoder.fc1.weight.grad is not None
    assert model.node_encoder.fc1.weight.grad[:, 6:].abs().sum() > 0  # the condition's columns
    edo = InverseModel(ModelConfig())
    assert edo.node_encoder.fc1.in_features == 2 * 3 + ModelConfig().hidden
    nc = InverseModel(ModelConfig(variant=Variant.NC))
    assert nc.node_encoder.fc1.in_features == 6 and nc.cond_encoder is None


def test_attention_weights_sum_to_one_over_nodes() -> None:
    cfg = ModelConfig()
    x = _inputs(cfg)
    ada = EdoNet(cfg).adaptation
    assert ada is not None
    z_hat, alpha = ada.pool(x["obs_graphs"], x["obs_forces"])
    assert z_hat.shape == (B, T, 32) and alpha.shape == (B, T, V)
    assert (alpha > 0).all()
    assert torch.allclose(alpha.sum(-1), torch.ones(B, T))


def test_z_is_the_last_rnn_state_started_from_z0() -> None:
    cfg = ModelConfig()
    x = _inputs(cfg)
    ada = EdoNet(cfg).adaptation
    assert ada is not None
    w_ih, w_hh, b_ih, b_hh = (
        ada.rnn.get_parameter(n)
        for n in ("weight_ih_l0", "weight_hh_l0", "bias_ih_l0", "bias_hh_l0")
    )
    with torch.no_grad():
        ada.z0.normal_()
        z_hat, _ = ada.pool(x["obs_graphs"], x["obs_forces"])
        h = ada.z0.expand(B, -1)
        for t in range(T):
            h = torch.tanh(z_hat[:, t] @ w_ih.T + b_ih + h @ w_hh.T + b_hh)
        assert torch.allclose(ada(x["obs_graphs"], x["obs_forces"]), h, atol=1e-6)


# --- clear errors --------------------------------------------------------------------------


def test_edo1_refuses_more_than_one_observation() -> None:
    cfg = ModelConfig(variant=Variant.EDO1)
    x = _inputs(cfg, t=3)
    with pytest.raises(
        UsageError, match=r"exactly one exploratory observation \(T = 1\); got T = 3"
    ):
        _forward(EdoNet(cfg), x)
    with pytest.raises(UsageError, match="exactly one exploratory observation"):
        InverseModel(cfg)(
            x["graph"], x["graph"], obs_graphs=x["obs_graphs"], obs_forces=x["obs_forces"]
        )


def test_missing_or_malformed_inputs_are_usage_errors() -> None:
    cfg = ModelConfig()
    x = _inputs(cfg)
    edo = EdoNet(cfg)
    with pytest.raises(UsageError, match="needs the exploratory observations"):
        edo(x["graph"], x["action"])
    with pytest.raises(UsageError, match=r"graph must have shape \(B, 64, 3\)"):
        edo(x["graph"][:, :10], x["action"], obs_graphs=x["obs_graphs"], obs_forces=x["obs_forces"])
    with pytest.raises(UsageError, match="observation forces must have shape"):
        edo(
            x["graph"], x["action"], obs_graphs=x["obs_graphs"], obs_forces=x["obs_forces"][..., :6]
        )
    with pytest.raises(UsageError, match="action must have shape"):
        edo(x["graph"], x["action"][:2], obs_graphs=x["obs_graphs"], obs_forces=x["obs_forces"])
    with pytest.raises(UsageError, match="pass params"):
        EdoNet(ModelConfig(variant=Variant.OF))(x["graph"], x["action"])
    with pytest.raises(UsageError, match="not a forward-model variant"):
        EdoNet(ModelConfig(variant=Variant.OI))
    with pytest.raises(UsageError, match="not an inverse-model variant"):
        InverseModel(ModelConfig(variant=Variant.OF))


def test_config_validation_and_round_trip() -> None:
    cfg = ModelConfig(variant=Variant.OS, rows=6, connectivity=Connectivity.EIGHT, residual=False)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.to_dict()["variant"] == "OS" and cfg.to_dict()["connectivity"] == 8
    with pytest.raises(ConfigError, match="Unknown model config keys: colour"):
        ModelConfig.from_dict({"colour": 1})
    with pytest.raises(ConfigError, match="Invalid model config value"):
        ModelConfig.from_dict({"variant": "XYZ"})
    with pytest.raises(ConfigError, match="at least 2 rows"):
        ModelConfig(rows=1)
    with pytest.raises(ConfigError, match="M must be a positive integer"):
        ModelConfig(M=0)
    with pytest.raises(ConfigError, match="must be a Variant"):
        ModelConfig(variant="EDO")  # type: ignore[arg-type]
    per_node = ModelConfig(explore_scale=ObservationScale.PER_NODE, explore_forces=False)
    assert ModelConfig.from_dict(per_node.to_dict()) == per_node
    assert per_node.to_dict()["explore_scale"] == "per-node"
    # a checkpoint written before the switches existed reads as the paper's inputs
    old = {k: v for k, v in ModelConfig().to_dict().items() if not k.startswith("explore_")}
    assert ModelConfig.from_dict(old) == ModelConfig()
    with pytest.raises(ConfigError, match="explore_forces must be true or false, not 'no'"):
        ModelConfig(explore_forces="no")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="Invalid model config value"):
        ModelConfig.from_dict({"explore_scale": "per-cloth"})


# --- f_φ's input switches -------------------------------------------------------------------


def test_without_forces_z_reads_the_graphs_alone() -> None:
    torch.manual_seed(0)
    on, off = EdoNet(ModelConfig()), EdoNet(ModelConfig(explore_forces=False))
    off.load_state_dict(on.state_dict())
    x = _inputs(ModelConfig())
    other = dict(x, obs_forces=x["obs_forces"] + 5.0)
    assert on.adaptation is not None and off.adaptation is not None
    z_on = [on.adaptation(x["obs_graphs"], f) for f in (x["obs_forces"], other["obs_forces"])]
    z_off = [off.adaptation(x["obs_graphs"], f) for f in (x["obs_forces"], other["obs_forces"])]
    assert not torch.allclose(z_on[0], z_on[1])
    torch.testing.assert_close(z_off[0], z_off[1])
    # the same as the paper's module given zero wrenches, on the C++ and the autograd path
    zero = torch.zeros_like(x["obs_forces"])
    torch.testing.assert_close(z_off[0], on.adaptation(x["obs_graphs"], zero))
    torch.testing.assert_close(
        off.adaptation.forward_autograd(x["obs_graphs"], other["obs_forces"]), z_off[0]
    )
    # the graphs still reach z, with a gradient
    g = x["obs_graphs"].clone().requires_grad_(True)
    off.adaptation(g, x["obs_forces"]).sum().backward()
    assert g.grad is not None and g.grad.abs().sum() > 0


def test_per_node_scale_standardises_each_node_by_the_train_statistics() -> None:
    torch.manual_seed(0)
    cfg = ModelConfig(explore_scale=ObservationScale.PER_NODE)
    model, plain = EdoNet(cfg), EdoNet(ModelConfig())
    ada, ref = model.adaptation, plain.adaptation
    assert ada is not None and ref is not None
    ref.load_state_dict(
        {k: v for k, v in ada.state_dict().items() if k not in ("node_mean", "node_std")}
    )
    gen = torch.Generator().manual_seed(1)
    node_offset = torch.randn(V, 3, generator=gen)
    train = node_offset + 0.1 * torch.randn(20, 6, V, 3, generator=gen)
    train[..., 0, 0] = 0.5  # a node that never moves keeps the floor, not a zero std
    ada.set_node_statistics(train)
    flat = train.reshape(-1, V, 3).double()
    torch.testing.assert_close(ada.node_mean, flat.mean(0).float())
    assert float(ada.node_std[0, 0]) == pytest.approx(1e-2)
    torch.testing.assert_close(ada.node_std[1:], flat.std(0, unbiased=False)[1:].float())
    assert {"adaptation.node_mean", "adaptation.node_std"} <= set(model.state_dict())
    assert not {"adaptation.node_mean", "adaptation.node_std"} & set(plain.state_dict())
    x = _inputs(cfg)
    scaled = (x["obs_graphs"] - ada.node_mean) / ada.node_std
    torch.testing.assert_close(
        ada(x["obs_graphs"], x["obs_forces"]), ref(scaled.contiguous(), x["obs_forces"])
    )
    torch.testing.assert_close(
        ada.forward_autograd(x["obs_graphs"], x["obs_forces"]),
        ada(x["obs_graphs"], x["obs_forces"]),
    )
    # the statistics travel with the weights
    again = EdoNet(cfg)
    again.load_state_dict(model.state_dict())
    assert again.adaptation is not None
    torch.testing.assert_close(again.adaptation.node_mean, ada.node_mean)
    with pytest.raises(UsageError, match="Per-node statistics need at least two observed graphs"):
        ada.set_node_statistics(train[:1, :1])


# --- the dense model equals the edge-list reference ----------------------------------------


@pytest.mark.parametrize(
    "cfg",
    [
        ModelConfig(),
        ModelConfig(variant=Variant.NC, residual=False),
        ModelConfig(variant=Variant.OF, rows=5, cols=7, connectivity=Connectivity.EIGHT),
        ModelConfig(variant=Variant.OS, rows=3, cols=4, force_dim=6, action_dim=2, M=2),
    ],
    ids=["EDO-8x8", "NC-plain", "OF-5x7-8conn", "OS-3x4"],
)
def test_dense_model_equals_edge_list_reference(cfg: ModelConfig) -> None:
    torch.manual_seed(1)
    dense = EdoNet(cfg).double()
    ref = EdgeListEdoNet.from_dense(dense)
    x = {k: t.double() for k, t in _inputs(cfg).items()}
    out, out_ref = _forward(dense, x), _forward(ref, x)
    assert torch.allclose(out, out_ref, rtol=1e-9, atol=1e-12)
    (out * out_ref.detach().cos()).sum().backward()
    (out_ref * out_ref.detach().cos()).sum().backward()
    for (name, p), p_ref in zip(dense.named_parameters(), ref.parameters(), strict=True):
        if p.grad is None:  # e.g. OS's parameter head, unused by this loss
            assert p_ref.grad is None, name
            continue
        assert p_ref.grad is not None, name
        assert torch.allclose(p.grad, p_ref.grad, rtol=1e-9, atol=1e-12), name
    # and in float32, as trained
    dense32, ref32 = EdoNet(cfg), None
    ref32 = EdgeListEdoNet.from_dense(dense32)
    x32 = _inputs(cfg)
    assert torch.allclose(_forward(dense32, x32), _forward(ref32, x32), atol=1e-5)


# --- training: determinism and overfitting -------------------------------------------------


def _train(model: nn.Module, data: tuple[torch.Tensor, ...], steps: int, lr: float) -> list[float]:
    graph, action, obs_graphs, obs_forces, target = data
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    losses = []
    for step in range(steps):
        if step == int(0.6 * steps):
            for group in opt.param_groups:
                group["lr"] = lr / 10
        opt.zero_grad(set_to_none=True)
        out = model(graph, action, obs_graphs=obs_graphs, obs_forces=obs_forces).delta
        loss = torch.nn.functional.mse_loss(out, target)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses


def _stiffness_dataset() -> tuple[torch.Tensor, ...]:
    """Four cloths on the same flat grid with the same action: only the exploratory
    observations (stretch and pulling force) reveal the stiffness k, and the sag scales as 1/k."""
    ys, xs = torch.meshgrid(torch.linspace(-1, 1, 8), torch.linspace(-1, 1, 8), indexing="ij")
    base = torch.stack([xs, ys, torch.zeros_like(xs)], -1).reshape(-1, 3)
    k = torch.tensor([0.5, 1.0, 1.5, 2.0])
    action = torch.full((4, 1), 0.5)
    t = torch.linspace(0.25, 1.0, 3)
    obs_graphs = base.repeat(4, 3, 1, 1)
    obs_graphs[..., 1] *= (1 + 0.2 * t / k[:, None])[..., None]
    obs_forces = (k[:, None, None] * t[None, :, None]) * torch.linspace(-1, 1, 12)
    sag = 1 - (base[:, 0] ** 2 + base[:, 1] ** 2) / 2
    scale = (action / k[:, None]).unsqueeze(-1)  # (4, 1, 1)
    target = scale * torch.stack([0.3 * base[:, 0], 0.3 * base[:, 1], sag], -1)
    return base.repeat(4, 1, 1), action, obs_graphs, obs_forces, target / target.std()


def test_training_is_deterministic_on_cpu() -> None:
    data = _stiffness_dataset()

    def run() -> tuple[list[float], dict[str, torch.Tensor]]:
        torch.manual_seed(1234)
        model = EdoNet(ModelConfig())
        return _train(model, data, steps=5, lr=1e-3), model.state_dict()

    (l1, s1), (l2, s2) = run(), run()
    assert l1 == l2
    assert s1.keys() == s2.keys() and all(torch.equal(s1[k], s2[k]) for k in s1)


@pytest.mark.slow
def test_edo_net_overfits_a_tiny_dataset_that_needs_z() -> None:
    data = _stiffness_dataset()
    target = data[-1]
    mean_square = target.square().mean().item()
    # NC sees identical inputs for all four cloths, so it cannot beat predicting their mean.
    nc_bound = (target - target.mean(0)).square().mean().item() / mean_square
    assert nc_bound > 0.2
    torch.manual_seed(0)
    losses = _train(EdoNet(ModelConfig()), data, steps=500, lr=5e-3)
    assert losses[-1] / mean_square < 1e-3, [f"{x / mean_square:.1e}" for x in losses[::50]]
    assert math.isfinite(losses[-1])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu() -> None:
    cfg = ModelConfig()
    model = EdoNet(cfg)
    x = _inputs(cfg)
    want = _forward(model, x)
    got = _forward(model.cuda(), {k: t.cuda() for k, t in x.items()})
    assert torch.allclose(got.cpu(), want, atol=1e-4)
