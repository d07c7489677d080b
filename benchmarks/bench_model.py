"""EDO-Net training: the one CPU fast path against plain autograd and ``torch.compile``.

The model's CPU fast path runs both passes of both modules from C++ with a hand-written backward
and the fused edge kernels (``edopipe/model/edge_kernels.cpp``); autograd through
``forward_autograd`` is the reference (and the CUDA path). Three comparisons:

- **Whole job**: the demo's train settings (``pipelines/sim-quick.toml``: 30 epochs, batch 8,
  T = 5, Adam at lr 1e-3, one thread) through :class:`edopipe.train.Trainer` on a small
  learnable dataset of the demo's size (8 training cloths x 10 datapoints, 4 test cloths), then
  the test MSE. Each path trains a fresh model from the same seed; torch.compile's time includes
  compiling it (as each run of a pipeline, a fresh process, would). The three paths reach the
  same test error (shown in the note), so the wall time to it is the wall time of the job.
- **Step**: one training step at batch 8 (forward, backward, Adam), the same three paths.
- **Dense vs edge list**: the fast path against the edge-list (index_add_) reference model.

Repetitions are interleaved (one of each path in turn) and the medians reported, since the
machine is shared and noisy.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable

import torch
import torch._dynamo
import torch.nn.functional as F

from benchmarks.common import Row, interleaved
from benchmarks.reference_edgelist import EdgeListEdoNet
from edopipe.model import EdoNet, ModelConfig, Variant
from edopipe.model.kernels import disabled, edge_kernels
from edopipe.train.config import TrainConfig
from edopipe.train.device import DeviceData
from edopipe.train.trainer import Trainer, adam

T_OBS = 5
THREADS_ENV = "EDOPIPE_BENCH_THREADS"
JOB_EPOCHS = 30  # sim-quick.toml's train stage
JOB_TRAIN, JOB_TEST, JOB_POINTS = 8, 4, 10  # cloths of the demo's train and test splits x points
PATHS = ("C++ fast path", "autograd", "torch.compile")


def _threads() -> int:
    """CPU threads for the step rows: $EDOPIPE_BENCH_THREADS, else every core this process has."""
    env = os.environ.get(THREADS_ENV, "")
    return int(env) if env.isdigit() and int(env) > 0 else len(os.sched_getaffinity(0))


def _medians(fns: list[Callable[[], object]], repeat: int) -> list[float]:
    """Median wall time of each function over ``repeat`` interleaved rounds."""
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            times[i].append(time.perf_counter() - t0)
    return [statistics.median(t) for t in times]


def _on_path(path: str, fn: Callable[[], object]) -> object:
    """Run ``fn`` with the C++ passes (the fast path) or without them (autograd, compile)."""
    if path == PATHS[0]:
        return fn()
    with disabled():
        return fn()


def _model(path: str, cfg: ModelConfig) -> torch.nn.Module:
    torch.manual_seed(0)
    model = EdoNet(cfg)
    if path == PATHS[2]:
        torch._dynamo.reset()  # a cold compile, as in a fresh process
        return torch.compile(model)  # type: ignore[return-value]
    return model


# --------------------------------------------------------------------------------------------
# The whole job


def _job_data(n_samples: int, seed: int) -> DeviceData:
    """A learnable split: δG depends on the action and on a per-cloth stiffness that only the
    exploratory observations reveal (as in the real task)."""
    g = torch.Generator().manual_seed(seed)
    cfg = ModelConfig()
    v, f = cfg.nodes, cfg.force_dim
    n = n_samples * JOB_POINTS
    k = 0.5 + 1.5 * torch.rand(n_samples, generator=g)  # stiffness per cloth
    base = torch.randn(v, 3, generator=g)
    obs_graphs = base + torch.randn(n_samples, T_OBS, v, 3, generator=g) * 0.1
    obs_graphs[..., 2] += (1 / k).view(-1, 1, 1) * torch.linspace(0, 1, T_OBS).view(1, -1, 1)
    obs_forces = k.view(-1, 1, 1) * torch.linspace(0, 1, T_OBS).view(1, -1, 1).expand(-1, -1, f)
    sample = torch.arange(n_samples).repeat_interleave(JOB_POINTS)
    action = torch.rand(n, 1, generator=g) * 2 - 1
    g0 = base + torch.randn(n, v, 3, generator=g) * 0.1
    delta = torch.tanh(g0) * (action / k[sample].view(-1, 1)).view(-1, 1, 1)
    return DeviceData(
        g0=g0,
        gt=g0 + delta,
        delta=delta,
        action=action,
        sample=sample,
        obs_graphs=obs_graphs,
        obs_forces=obs_forces.contiguous(),
        params=None,
        n=n,
    )


def _job(path: str, train: DeviceData, test: DeviceData, out: dict[str, float]) -> None:
    """Train the demo's recipe from scratch on ``path``; record the test MSE in ``out``."""
    cfg = TrainConfig(variant=Variant.EDO, env="bandage", T=T_OBS, epochs=JOB_EPOCHS)

    def run() -> None:
        trainer = Trainer(_model(path, cfg.model), cfg, train, None, torch.device("cpu"))
        for epoch in range(1, cfg.epochs + 1):
            trainer.train_epoch(epoch)
        out[path] = float(trainer.evaluate(test)[0])

    _on_path(path, run)


def _job_rows(repeat: int) -> list[Row]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the pipelines train (threads = 1)
    try:
        train, test = _job_data(JOB_TRAIN, 0), _job_data(JOB_TEST, 1)
        errors: dict[str, float] = {}
        fns = [lambda p=p: _job(p, train, test, errors) for p in PATHS]  # type: ignore[misc]
        ours, plain, compiled = _medians(fns, repeat)
    finally:
        torch.set_num_threads(threads)
    mse = ", ".join(f"{p} {errors[p]:.4g}" for p in PATHS)
    what = f"{JOB_EPOCHS} epochs, {JOB_TRAIN} cloths x {JOB_POINTS}, batch 8, 1 thread"
    return [
        Row(
            f"EDO-Net whole training job, sim-quick settings ({what}): fast path vs autograd",
            ours,
            plain,
            "s",
            "<= 0.67x",
            lower_is_better=True,
            note=f"median of {repeat}, interleaved; test MSE {mse}",
        ),
        Row(
            f"EDO-Net whole training job, sim-quick settings ({what}): fast path vs torch.compile",
            ours,
            compiled,
            "s",
            "<= 0.67x",
            lower_is_better=True,
            note="torch.compile of the autograd model, compile time included",
        ),
    ]


# --------------------------------------------------------------------------------------------
# One step


def _stepper(
    model: torch.nn.Module, batch: int, steps: int, device: torch.device
) -> Callable[[], None]:
    """A callable running ``steps`` training steps on data resident on ``device``."""
    cfg = ModelConfig()
    g = torch.Generator().manual_seed(0)

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g).to(device)

    graph, target = rand(batch, cfg.nodes, 3), rand(batch, cfg.nodes, 3)
    action = rand(batch, cfg.action_dim)
    obs_graphs, obs_forces = rand(batch, T_OBS, cfg.nodes, 3), rand(batch, T_OBS, cfg.force_dim)
    opt = adam(list(model.parameters()), lr=1e-3, weight_decay=1e-5)

    def run() -> None:
        for _ in range(steps):
            opt.zero_grad(set_to_none=True)
            out = model(graph, action, obs_graphs=obs_graphs, obs_forces=obs_forces)
            F.mse_loss(out.delta, target).backward()
            opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    return run


def _step_rows(label: str, steps: int, repeat: int) -> list[Row]:
    cpu = torch.device("cpu")
    runs = []
    for path in PATHS:
        fn = _stepper(_model(path, ModelConfig()).to(cpu), 8, steps, cpu)
        _on_path(path, fn)  # warm-up: allocator, kernels, compilation
        runs.append(lambda p=path, f=fn: _on_path(p, f))  # type: ignore[misc]
    ours, plain, compiled = (t / steps for t in _medians(runs, repeat))
    note = f"{ours * 1e3:.2f} ms; autograd {plain * 1e3:.2f} ms; compile {compiled * 1e3:.2f} ms"
    return [
        Row(
            f"EDO-Net train steps/s, batch 8 ({label}): fast path vs autograd",
            1 / ours,
            1 / plain,
            "steps/s",
            note=note,
        ),
        Row(
            f"EDO-Net train steps/s, batch 8 ({label}): fast path vs torch.compile",
            1 / ours,
            1 / compiled,
            "steps/s",
        ),
    ]


def _compare(device: torch.device, batch: int, steps: int, repeat: int) -> tuple[float, float]:
    """Seconds per training step of (dense, edge-list reference), best of ``repeat``."""
    torch.manual_seed(0)
    dense = EdoNet(ModelConfig()).to(device)
    ref = EdgeListEdoNet.from_dense(dense)
    ours, theirs = _stepper(dense, batch, steps, device), _stepper(ref, batch, steps, device)
    ours()  # warm-up: allocator, kernels, cached edge lists
    theirs()
    a, b = interleaved(ours, theirs, repeat=repeat)
    return a / steps, b / steps


def _edge_list_rows(
    device: torch.device, label: str, plan: dict[int, tuple[int, int]]
) -> list[Row]:
    rows = []
    for batch, (steps, repeat) in plan.items():
        ours, ref = _compare(device, batch, steps, repeat)
        if batch == 8:
            rows.append(
                Row(
                    f"EDO-Net train steps/s, batch 8 ({label}): dense vs edge list",
                    1 / ours,
                    1 / ref,
                    "steps/s",
                    target=">= 3x" if device.type == "cpu" else "",
                    note=f"{ours * 1e3:.2f} ms vs {ref * 1e3:.2f} ms per step",
                )
            )
        else:
            rows.append(
                Row(
                    f"EDO-Net train samples/s, batch {batch} ({label}): dense vs edge list",
                    batch / ours,
                    batch / ref,
                    "samples/s",
                )
            )
    return rows


def run() -> list[Row]:
    """The fast path against autograd and torch.compile, and the dense model against edge lists."""
    threads, before = _threads(), torch.get_num_threads()
    built = edge_kernels() is not None
    rows = _job_rows(repeat=3) if built else []
    torch.set_num_threads(threads)
    try:
        load = os.getloadavg()[0]
        label = f"CPU, {threads} thread{'s' if threads > 1 else ''}, load {load:.1f}"
        if built:
            rows += _step_rows(label, steps=20, repeat=5)
        kernels = "C++ fast path" if built else "no kernels (build failed): autograd"
        rows += _edge_list_rows(
            torch.device("cpu"), f"{label}, {kernels}", {8: (20, 5), 256: (2, 3)}
        )
        if torch.cuda.is_available():
            name = torch.cuda.get_device_name(0)
            rows += _edge_list_rows(
                torch.device("cuda"), f"CUDA, {name}, autograd", {8: (50, 5), 256: (20, 5)}
            )
        return rows
    finally:
        torch.set_num_threads(before)


if __name__ == "__main__":
    for row in run():
        print(
            f"{row.name}: ours {row.ours:.4g} vs reference {row.reference:.4g} {row.unit} "
            f"= {row.ratio:.2f}x {row.note}"
        )
