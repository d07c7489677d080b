"""Issue-6 benchmarks: one training epoch of a sim-paper-sized split, through edopipe.train.

The data are synthetic tensors of the paper's size (Section V-B): 143 samples x 30 datapoints
in one environment, 80 % of the samples (115, so 3450 datapoints) in the train split, T = 5
exploratory observations of an 8 x 8 graph, batch 8. "ours" is one epoch of
:meth:`edopipe.train.Trainer.train_epoch` (seeded permutation, on-device gathers, loss
accumulated on the device, one host sync per epoch); "reference" is the same number of raw model
steps on batches gathered beforehand (forward, MSE, backward, a step of the trainer's Adam,
``edopipe.train.adam``), so the ratio is the trainer's overhead (~1x means none). Timed with
one intra-op thread on the CPU, or on CUDA when present.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from benchmarks.common import Row, interleaved
from edopipe.datasets.splitter import split_counts
from edopipe.model import EdoNet, ModelConfig, Variant
from edopipe.train.config import TrainConfig, resolve_device
from edopipe.train.device import DeviceData
from edopipe.train.trainer import Trainer, adam

SAMPLES = 143
DATAPOINTS = 30  # per sample and environment
TRAIN_SAMPLES = split_counts(SAMPLES, (0.8, 0.1, 0.1))[0]  # 115, as `edopipe split` assigns
LENGTH = 30  # recorded exploratory observations
T = 5
BATCH = 8
V = 64
FORCE = 12


def _data(device: torch.device) -> DeviceData:
    gen = torch.Generator().manual_seed(0)
    n = TRAIN_SAMPLES * DATAPOINTS

    def rnd(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen).to(device)

    return DeviceData(
        g0=rnd(n, V, 3),
        gt=rnd(n, V, 3),
        delta=rnd(n, V, 3),
        action=rnd(n, 1),
        sample=torch.arange(TRAIN_SAMPLES).repeat_interleave(DATAPOINTS).to(device),
        obs_graphs=rnd(TRAIN_SAMPLES, T, V, 3),
        obs_forces=rnd(TRAIN_SAMPLES, T, FORCE),
        params=None,
        n=n,
    )


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def run() -> list[Row]:
    """Wall time per sim-paper epoch and steps/s: trainer against the raw model step."""
    device = resolve_device("auto")
    threads = torch.get_num_threads()
    if device.type == "cpu":
        torch.set_num_threads(1)
    try:
        d = _data(device)
        cfg = TrainConfig(variant=Variant.EDO, env="bandage", T=T, epochs=1, batch_size=BATCH)
        torch.manual_seed(0)
        trainer = Trainer(EdoNet(cfg.model), cfg, d, None, device)
        torch.manual_seed(0)
        raw = EdoNet(ModelConfig(variant=Variant.EDO)).to(device)
        opt = adam(list(raw.parameters()), lr=1e-3, weight_decay=1e-5)  # the trainer's
        order = torch.randperm(d.n, generator=torch.Generator().manual_seed(1)).to(device)
        assert d.obs_graphs is not None and d.obs_forces is not None
        batches = []
        for idx in order.split(BATCH):
            s = d.sample[idx]
            batches.append(
                (d.g0[idx], d.action[idx], d.obs_graphs[s], d.obs_forces[s], d.delta[idx])
            )
        steps = len(batches)
        epoch = [0]

        def ours() -> None:
            epoch[0] += 1
            float(trainer.train_epoch(epoch[0])[0])  # the per-epoch sync is part of the cost

        def reference() -> None:
            total = torch.zeros((), device=device)
            for g, a, og, of, delta in batches:
                opt.zero_grad(set_to_none=True)
                loss = F.mse_loss(raw(g, a, obs_graphs=og, obs_forces=of).delta, delta)
                loss.backward()
                opt.step()
                total += loss.detach()
            float(total)
            _sync(device)

        t_ours, t_ref = interleaved(ours, reference, repeat=2)  # the best of 2: warm-up excluded
    finally:
        torch.set_num_threads(threads)
    where = f"{device.type}" + (", 1 thread" if device.type == "cpu" else "")
    size = f"{TRAIN_SAMPLES} samples x {DATAPOINTS} = {d.n} datapoints, T={T}, batch {BATCH}"
    return [
        Row(
            f"train epoch sim-paper EDO-Net ({size}, {where})",
            t_ours,
            t_ref,
            "s/epoch",
            "~1x",
            lower_is_better=True,
            note=f"{steps} steps; the paper's 5000 epochs take {5000 * t_ours / 3600:.1f} h here",
        ),
        Row(
            f"train steps/s batch {BATCH}: trainer vs raw model step ({where})",
            steps / t_ours,
            steps / t_ref,
            "steps/s",
            ">=0.95x",
        ),
    ]


if __name__ == "__main__":
    for r in run():
        print(r)
