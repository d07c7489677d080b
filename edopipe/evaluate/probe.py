"""Decoding physical properties from z: a probe MLP per run and T, seen against unseen cloths.

For every forward EDO, EDO1 or OS run, f_φ is frozen and an MLP (3 hidden layers of 64, ReLU)
is refitted for every T, full batch with Adam, from z standardised with the train samples' mean
and std at that T (so that every T is probed on the same scale, whatever the spread of z) to
the normalised ground-truth parameters of the train samples; its MSE on the train (seen) and
test (unseen) samples is reported against T, over all parameters and for each one (which
property z carries, and which it does not). The observations follow the run's own rule.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from edopipe.datasets.shards import model_param_names
from edopipe.evaluate.report import ProbeRow
from edopipe.evaluate.scoring import Data, Run
from edopipe.model import Variant
from edopipe.train.config import display_name
from edopipe.train.device import DeviceData, param_statistics, prepare_data
from edopipe.train.groundtruth import complete
from edopipe.train.params import exploration_indices

__all__ = ["probe_inputs", "probe_run"]


def _probe_mlp(p: int, out: int) -> nn.Module:
    return nn.Sequential(
        nn.Linear(p, 64),
        nn.ReLU(),
        nn.Linear(64, 64),
        nn.ReLU(),
        nn.Linear(64, 64),
        nn.ReLU(),
        nn.Linear(64, out),
    )


@torch.no_grad()
def _z(run: Run, d: DeviceData) -> Tensor:
    adaptation = getattr(run.loaded.model, "adaptation", None)
    assert adaptation is not None and d.obs_graphs is not None and d.obs_forces is not None
    return adaptation(d.obs_graphs, d.obs_forces)  # type: ignore[no-any-return]


def _fit_probe(z_train: Tensor, y_train: Tensor, epochs: int, seed: int) -> nn.Module:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        mlp = _probe_mlp(z_train.shape[1], y_train.shape[1])
    mlp.to(z_train.device)
    opt = torch.optim.Adam(mlp.parameters(), lr=1e-3)
    for _ in range(epochs):
        opt.zero_grad(set_to_none=True)
        loss = torch.nn.functional.mse_loss(mlp(z_train), y_train)
        loss.backward()
        opt.step()
    return mlp.eval()


def probe_inputs(run: Run, data: Data, split: str, T: int) -> dict[str, tuple[Tensor, Tensor]]:
    """z after T observations (the run's own rule) and the normalised ground-truth parameters,
    of the train and ``split`` cloths that have every physical property: ``{name: (z, y)}``."""
    card = data.card(run.dataset_dir)
    mean, std = param_statistics(card)
    mean, std = mean.to(data.device), std.to(data.device)
    idx = exploration_indices(data.length(run.dataset_dir), T, run.cfg.explore_sampling)
    out = {}
    for name in ("train", split):
        st = data.split(run.dataset_dir, name, run.cfg.env)
        d = prepare_data(st, indices=idx, params_norm=None, device=data.device)
        rows_ = torch.nonzero(_complete(data, run, name)).flatten()
        y = st.params.to(data.device, torch.float32).index_select(0, rows_)
        out[name] = (_z(run, d).index_select(0, rows_), (y - mean) / std)
    return out


def probe_run(
    run: Run, data: Data, split: str, T_values: Sequence[int], epochs: int, seed: int
) -> list[ProbeRow]:
    length = data.length(run.dataset_dir)
    rows = []
    Ts = [1] if run.cfg.variant is Variant.EDO1 else [t for t in T_values if 1 <= t <= length]
    # Only the cloths with every physical property are fitted and scored.
    keep = {n: _complete(data, run, n) for n in ("train", split)}
    names = tuple(model_param_names(data.card(run.dataset_dir)))
    for T in Ts:
        inputs = probe_inputs(run, data, split, T)
        zs = {k: z for k, (z, _) in inputs.items()}
        ys = {k: y for k, (_, y) in inputs.items()}
        z_mean = zs["train"].mean(0)
        z_std = zs["train"].std(0, unbiased=False).clamp_min(1e-6)
        zs = {k: (v - z_mean) / z_std for k, v in zs.items()}
        mlp = _fit_probe(zs["train"], ys["train"], epochs, seed)
        with torch.no_grad():
            seen = (mlp(zs["train"]) - ys["train"]).pow(2).mean(0)  # per parameter
            unseen = (mlp(zs[split]) - ys[split]).pow(2).mean(0)
        rows.append(
            ProbeRow(
                label=display_name(run.cfg.variant),
                variant=run.cfg.variant.value,
                env=run.env,
                run=run.loaded.name,
                T=T,
                train_T=run.cfg.T,
                seen=float(seen.mean()),
                unseen=float(unseen.mean()),
                seen_n=(int(keep["train"].sum()), keep["train"].numel()),
                unseen_n=(int(keep[split].sum()), keep[split].numel()),
                params=names,
                seen_each=tuple(float(x) for x in seen),
                unseen_each=tuple(float(x) for x in unseen),
            )
        )
    return rows


def _complete(data: Data, run: Run, split: str) -> Tensor:
    return complete(data.split(run.dataset_dir, split, run.cfg.env).params)
