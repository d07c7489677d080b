"""The C++ passes (hand-written backward, fused edge kernels) against autograd, the reference."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest
import torch

from edopipe.model import Connectivity, EdoNet, ModelConfig, Variant, kernels
from tests.loglines import log_lines_fixture  # noqa: F401 (the fixture log_lines)

V = 64


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def built() -> object:
    module = kernels.edge_kernels()
    if module is None:
        pytest.skip("the edge kernels could not be built here (no g++ or ninja)")
    return module


def _edge_inputs(b: int, h: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    fm = EdoNet(ModelConfig(hidden=h)).dynamics
    g = torch.Generator().manual_seed(seed)
    k = fm.table("nbr").numel() // V
    proj = torch.randn(V * b, 4 * h, generator=g)
    e = torch.randn(k, V, b * h, generator=g)
    e[:, ::7] = -torch.inf  # padding slots, as in the model
    grad = torch.randn(V * b, 2 * h, generator=g)
    return proj, e, fm.table("nbr"), torch.tensor(fm.k1), grad


def test_kernels_refuse_tensors_they_cannot_index(built: object) -> None:
    proj, e, nbr, k1, _ = _edge_inputs(2, 8)
    strided = e.transpose(1, 2).contiguous().transpose(1, 2)
    with pytest.raises(RuntimeError, match="contiguous tensors only"):
        built.edge_sums_forward(proj, strided, nbr, int(k1), 2)  # type: ignore[attr-defined]


def test_strided_float32_inputs_take_the_cpp_passes_with_the_same_result(built: object) -> None:
    model = EdoNet(ModelConfig())
    pos = torch.randn(V, 2, 3).transpose(0, 1)
    graphs = torch.randn(2, V, 5, 3).transpose(1, 2)
    forces, action = torch.randn(2, 5, model.config.force_dim), torch.randn(2, 1)
    out = model(pos, action, obs_graphs=graphs, obs_forces=forces)
    assert _native(out.delta) and out.z is not None and _native(out.z)
    dense = model(pos.contiguous(), action, obs_graphs=graphs.contiguous(), obs_forces=forces)
    assert torch.equal(out.delta, dense.delta)


def _native(t: torch.Tensor) -> bool:
    """Whether ``t`` came out of the C++ passes (one autograd node of edonet's Functions)."""
    return type(t.grad_fn).__name__ in ("_ForwardFnBackward", "_AdaptationFnBackward")


def _grads(module: torch.nn.Module, fn: object, *args: torch.Tensor) -> list[torch.Tensor]:
    module.zero_grad(set_to_none=True)
    out = fn(*args)  # type: ignore[operator]
    (out * torch.linspace(-1, 1, out.numel()).view_as(out).to(out.dtype)).sum().backward()
    return [out.detach()] + [p.grad.clone() for p in module.parameters() if p.grad is not None]


CASES = list(itertools.product([Variant.EDO, Variant.NC], [True, False], list(Connectivity)))


@pytest.mark.parametrize(("variant", "residual", "connectivity"), CASES)
@pytest.mark.parametrize("hidden", [32, 20])  # the compiled width and any other
def test_forward_module_backward_equals_autograd(
    built: object, variant: Variant, residual: bool, connectivity: Connectivity, hidden: int
) -> None:
    torch.manual_seed(0)
    cfg = ModelConfig(variant=variant, residual=residual, connectivity=connectivity, hidden=hidden)
    fm = EdoNet(cfg).dynamics
    b = 3
    pos = torch.randn(b, V, 3)
    action = torch.randn(b, cfg.action_dim)
    z = torch.randn(b, cfg.p, requires_grad=True) if variant is Variant.EDO else None
    assert _native(fm(pos, action, z))
    fused = _grads(fm, lambda: fm(pos, action, z))
    z_fused = None if z is None else z.grad.clone()  # type: ignore[union-attr]
    if z is not None:
        z.grad = None
    reference = _grads(fm, lambda: fm.forward_autograd(pos, action, z))
    tol = 1e-5
    for got, want in zip(fused, reference, strict=True):
        torch.testing.assert_close(got, want, rtol=tol, atol=tol)
    if z is not None:
        torch.testing.assert_close(z_fused, z.grad, rtol=tol, atol=tol)


@pytest.mark.parametrize("t", [1, 5])
def test_adaptation_backward_equals_autograd(built: object, t: int) -> None:
    torch.manual_seed(1)
    model = EdoNet(ModelConfig())
    ad = model.adaptation
    assert ad is not None
    with torch.no_grad():
        ad.z0.normal_()
    graphs = torch.randn(4, t, V, 3)
    forces = torch.randn(4, t, ad.force_dim)
    assert _native(ad(graphs, forces))
    fused = _grads(ad, lambda: ad(graphs, forces))
    reference = _grads(ad, lambda: ad.forward_autograd(graphs, forces))
    # The attention bias shifts every logit alike, so its true gradient is 0: both give noise.
    rtol, atol = 1e-5, 1e-5
    for got, want in zip(fused, reference, strict=True):
        torch.testing.assert_close(got, want, rtol=rtol, atol=atol)


def test_float32_on_the_cpu_runs_both_modules_from_cpp(built: object) -> None:
    model = EdoNet(ModelConfig())
    graphs, forces = torch.randn(2, 5, V, 3), torch.randn(2, 5, model.config.force_dim)
    out = model(torch.randn(2, V, 3), torch.randn(2, 1), obs_graphs=graphs, obs_forces=forces)
    assert out.z is not None and _native(out.delta) and _native(out.z)
    model = model.double()
    out = model(
        torch.randn(2, V, 3).double(),
        torch.randn(2, 1).double(),
        obs_graphs=graphs.double(),
        obs_forces=forces.double(),
    )
    assert out.z is not None and out.delta.grad_fn is not None and out.z.grad_fn is not None
    assert not _native(out.delta) and not _native(out.z)  # float64: autograd


def test_inputs_that_need_gradients_go_through_autograd() -> None:
    model = EdoNet(ModelConfig(variant=Variant.NC))
    pos = torch.randn(2, V, 3, requires_grad=True)
    out = model(pos, torch.randn(2, 1)).delta
    assert out.grad_fn is not None and not _native(out)
    out.sum().backward()
    assert pos.grad is not None and pos.grad.abs().sum() > 0


def test_training_step_is_the_same_with_and_without_kernels() -> None:
    def step() -> list[torch.Tensor]:
        torch.manual_seed(2)
        model = EdoNet(ModelConfig())
        graphs = torch.randn(8, 5, V, 3)
        forces = torch.randn(8, 5, model.config.force_dim)
        out = model(torch.randn(8, V, 3), torch.randn(8, 1), obs_graphs=graphs, obs_forces=forces)
        out.delta.square().mean().backward()
        return [p.grad for p in model.parameters() if p.grad is not None]

    with_kernels = step()
    with kernels.disabled():
        assert kernels.edge_kernels() is None
        without = step()
    for a, b in zip(with_kernels, without, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_weights_go_to_cpp_by_name(built: object) -> None:
    ad = EdoNet(ModelConfig()).adaptation
    assert ad is not None
    weights = dict(ad.named_parameters())
    graphs, forces = torch.randn(2, 1, V, 3), torch.randn(2, 1, ad.force_dim)
    z, *_ = built.adapt_forward(graphs, forces, weights)  # type: ignore[attr-defined]
    torch.testing.assert_close(z, ad.forward_autograd(graphs, forces), rtol=1e-5, atol=1e-6)
    del weights["attention.bias"]
    with pytest.raises(RuntimeError, match="no parameter named attention.bias"):
        built.adapt_forward(graphs, forces, weights)  # type: ignore[attr-defined]


def test_kernels_are_off_when_the_environment_says_so(monkeypatch: pytest.MonkeyPatch) -> None:
    saved = dict(kernels._state)
    monkeypatch.setenv(kernels.ENV, "0")
    kernels._state.clear()
    try:
        assert kernels.edge_kernels() is None
    finally:
        kernels._state.clear()
        kernels._state.update(saved)


def test_every_copy_of_the_source_shares_one_build(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """torch rebuilds an extension whose source path changed: a second copy of edopipe (a
    wheel in another venv) compiles from the same digest-named copy of the source."""
    import torch.utils.cpp_extension as cpp

    calls: list[dict[str, object]] = []
    monkeypatch.setattr(cpp, "get_default_build_root", lambda: str(tmp_path / "root"))
    monkeypatch.setattr(cpp, "load", lambda **kw: calls.append(kw))
    other = tmp_path / "copy" / "edge_kernels.cpp"
    other.parent.mkdir()
    other.write_bytes(kernels._SOURCE.read_bytes())
    kernels._build()
    monkeypatch.setattr(kernels, "_SOURCE", other)
    kernels._build()
    first, second = calls
    assert first["sources"] == second["sources"]
    assert first["build_directory"] == second["build_directory"]
    (source,) = first["sources"]  # type: ignore[misc]
    assert Path(source).read_bytes() == other.read_bytes()
    assert Path(source).parent == Path(str(first["build_directory"]))


def test_the_first_build_and_its_failure_are_logged_never_printed(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    log_lines: list[str],
) -> None:
    import torch.utils.cpp_extension as cpp

    def no_compiler(**_: object) -> None:
        raise OSError("g++ not found")

    monkeypatch.setattr(cpp, "get_default_build_root", lambda: str(tmp_path))
    monkeypatch.setattr(cpp, "load", no_compiler)
    assert kernels._build() is None
    assert log_lines == [
        "edopipe: building the CPU edge kernels (once per machine, about a minute)...",
        "edopipe could not build its CPU edge kernels (OSError: g++ not found); training runs "
        f"through autograd instead, slower at small batches. Install g++ and ninja, or set "
        f"{kernels.ENV}=0 to silence this.",
    ]
    assert capsys.readouterr().err == ""
