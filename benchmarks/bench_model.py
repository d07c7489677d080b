"""EDO-Net training speed: the dense grid model against the edge-list (index_add_) reference.

Both train the same EDO-Net (8 x 8 grid, T = 5 observations, paper sizes) with the trainer's
Adam (edopipe.train.adam) and allocator setting on random normalised data; each timed call runs
several full training steps (forward, backward, Adam step), and the two models are timed
alternately. The dense model runs as the trainer runs it: hand-written backward passes and,
on the CPU, run from C++ with the fused edge kernels; one more CPU row runs it with the kernels
disabled (the same passes as torch operations from Python).
"""

from __future__ import annotations

import os
from collections.abc import Callable

import torch
import torch.nn.functional as F

from benchmarks.common import Row, interleaved
from benchmarks.reference_edgelist import EdgeListEdoNet
from edopipe.model import EdoNet, ModelConfig
from edopipe.model.kernels import disabled, edge_kernels
from edopipe.train import adam

T_OBS = 5
THREADS_ENV = "EDOPIPE_BENCH_THREADS"


def _threads() -> int:
    """CPU threads for the run: $EDOPIPE_BENCH_THREADS, else every core this process may use."""
    env = os.environ.get(THREADS_ENV, "")
    return int(env) if env.isdigit() and int(env) > 0 else len(os.sched_getaffinity(0))


def _trainer(model: EdoNet, batch: int, steps: int, device: torch.device) -> Callable[[], None]:
    """A callable running ``steps`` training steps on data resident on ``device``."""
    cfg = model.config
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


def _compare(device: torch.device, batch: int, steps: int, repeat: int) -> tuple[float, float]:
    """Seconds per training step of (dense, edge-list reference), best of ``repeat``."""
    torch.manual_seed(0)
    dense = EdoNet(ModelConfig()).to(device)
    ref = EdgeListEdoNet.from_dense(dense)
    ours, theirs = _trainer(dense, batch, steps, device), _trainer(ref, batch, steps, device)
    ours()  # warm-up: allocator, kernels, cached edge lists
    theirs()
    a, b = interleaved(ours, theirs, repeat=repeat)
    return a / steps, b / steps


def _rows(device: torch.device, label: str, plan: dict[int, tuple[int, int]]) -> list[Row]:
    rows = []
    for batch, (steps, repeat) in plan.items():
        ours, ref = _compare(device, batch, steps, repeat)
        if batch == 8:
            rows.append(
                Row(
                    f"EDO-Net train steps/s, batch 8 ({label})",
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
                    f"EDO-Net train samples/s, batch {batch} ({label})",
                    batch / ours,
                    batch / ref,
                    "samples/s",
                )
            )
    return rows


def run() -> list[Row]:
    """Training throughput of EDO-Net, dense against edge-list, on the CPU and on CUDA if any."""
    threads, before = _threads(), torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        load = os.getloadavg()[0]
        label = f"CPU, {threads} thread{'s' if threads > 1 else ''}, load {load:.1f}"
        kernels = (
            "C++ passes and edge kernels"
            if edge_kernels() is not None
            else "no kernels (build failed)"
        )
        rows = _rows(torch.device("cpu"), f"{label}, {kernels}", {8: (20, 5), 256: (2, 3)})
        with disabled():
            ours, ref = _compare(torch.device("cpu"), 8, 20, 5)
        rows.append(
            Row(
                f"EDO-Net train steps/s, batch 8 ({label}, kernels off)",
                1 / ours,
                1 / ref,
                "steps/s",
                note=f"torch operations only: {ours * 1e3:.2f} ms vs {ref * 1e3:.2f} ms per step",
            )
        )
        if torch.cuda.is_available():
            name = torch.cuda.get_device_name(0)
            rows += _rows(torch.device("cuda"), f"CUDA, {name}", {8: (50, 5), 256: (20, 5)})
        return rows
    finally:
        torch.set_num_threads(before)


if __name__ == "__main__":
    for row in run():
        print(
            f"{row.name}: ours {row.ours:.4g} vs reference {row.reference:.4g} {row.unit} "
            f"= {row.ratio:.2f}x {row.note}"
        )
