"""The qualitative figure: initial, true and predicted graphs of two test cloths per environment.

The two cloths are those with the most different (normalised) parameters; each row shows G0,
the true Gt and the EDO-Net and NC predictions at the cloth's largest action, in metres, with
the truth drawn over every prediction.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor

from edopipe.datasets.shards import statistics
from edopipe.evaluate.floors import varies
from edopipe.evaluate.report import GraphPanel, plot_graphs
from edopipe.evaluate.scoring import Data, Run, predict
from edopipe.model import Variant
from edopipe.train.config import display_name

__all__ = ["pick_samples", "qualitative"]


def pick_samples(params: Tensor, present: list[int]) -> list[int]:
    """Two samples with the most different (normalised) parameters, or the first and last.

    Only samples with every property are compared, when at least two have them all.
    """
    if len(present) <= 2:
        return present
    known = [s for s in present if params.shape[1] and bool(torch.isfinite(params[s]).all())]
    if len(known) >= 2:
        present = known
    p = params[present]
    if p.numel() and not bool(torch.isnan(p).any()):
        std = p.std(0, unbiased=False)
        q = (p - p.mean(0)) / torch.where(std > 0, std, torch.ones_like(std))
        best = max(
            itertools.combinations(range(len(present)), 2),
            key=lambda ij: float((q[ij[0]] - q[ij[1]]).pow(2).sum()),
        )
        return [present[best[0]], present[best[1]]]
    return [present[0], present[-1]]


def qualitative(
    env_runs: Sequence[Run], data: Data, split: str, out: Path, names: Sequence[str]
) -> Path | None:
    edo = next((r for r in env_runs if r.cfg.variant is Variant.EDO), None)
    nc = next((r for r in env_runs if r.cfg.variant is Variant.NC), None)
    runs = [r for r in (edo, nc) if r is not None]
    if not runs:
        return None
    first = runs[0]
    st = data.split(first.dataset_dir, split, first.cfg.env)
    stats = statistics(first.dataset_dir)
    pm, ps = (t.to(data.device) for t in stats[f"positions/{first.cfg.env}"])
    dm, ds = (t.to(data.device) for t in stats[f"delta/{first.cfg.env}"])
    present = sorted(set(st.sample.tolist()))
    chosen = pick_samples(st.params.cpu(), present)
    preds = {id(r): predict(r, data.prepared(r, split))[0] for r in runs}
    card = data.card(first.dataset_dir)
    rows, cols = int(card.graph["rows"]), int(card.graph["cols"])
    figure_rows = []
    for s in chosen:
        rows_of_s = torch.nonzero(st.sample == s).flatten()
        i = int(rows_of_s[torch.argmax(st.level.index_select(0, rows_of_s))])
        g0 = (st.g0[i] * ps + pm).cpu().numpy()
        gt = (st.gt[i] * ps + pm).cpu().numpy()
        panels = [
            GraphPanel("G0 (initial)", g0, rows, cols),
            GraphPanel("Gt (true)", gt, rows, cols),
        ]
        for r in runs:
            delta = (preds[id(r)][i] * ds + dm).cpu().numpy()
            panels.append(
                GraphPanel(f"{display_name(r.cfg.variant)}", g0 + delta, rows, cols, reference=gt)
            )
        # Name only the parameters that vary across the split (mass, size... are constant).
        allp = st.params.cpu()
        vary = [j for j in range(allp.shape[1]) if varies(allp[:, j])]
        p = [float(st.params[s, j]) for j in vary]
        known = all(math.isfinite(v) for v in p)
        shown = [names[j] for j in vary if j < len(names)]
        desc = ", ".join(f"{n} {v:.3g}" for n, v in zip(shown, p, strict=False)) if known else ""
        figure_rows.append((f"{st.sample_ids[s]}" + (f" ({desc})" if desc else ""), panels))
    title = f"{first.env}: initial, true and predicted graphs of test cloths, largest action"
    return plot_graphs(figure_rows, out, title=title)
