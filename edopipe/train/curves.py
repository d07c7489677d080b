"""The loss curve of a training run: ``loss_curve.png`` in the run folder.

Two panels, the train and val loss on a log axis against the epoch (left) and against the
cumulative wall time of the training epochs (right), with the best epoch (the checkpoint kept
in best.pt) marked in both. The losses come from ``metrics.jsonl``; the wall times from the
per-epoch timings of ``train.log``, the only place a run keeps them (wall time is not data: the
metrics and the run card stay free of it, so they are the same on every run). After a resume,
the last timing logged for an epoch counts, as its metrics line does.
"""

from __future__ import annotations

import io
import json
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from edopipe.errors import CorruptFileError
from edopipe.io.atomic import write_bytes_atomic

__all__ = ["LOSS_CURVE_NAME", "epoch_seconds", "plot_loss_curve", "write_loss_curve"]

LOSS_CURVE_NAME = "loss_curve.png"
_METRICS = "metrics.jsonl"
_LOG = "train.log"
_EPOCH_LINE = re.compile(r"^epoch (\d+) .*\((\d+(?:\.\d*)?(?:e[-+]?\d+)?) s\)\s*$")


def epoch_seconds(log_path: Path) -> dict[int, float]:
    """Wall seconds of each epoch from a train.log (the last line of an epoch wins)."""
    out: dict[int, float] = {}
    if not Path(log_path).is_file():
        return out
    for line in Path(log_path).read_text(errors="replace").splitlines():
        m = _EPOCH_LINE.match(line)
        if m:
            out[int(m.group(1))] = float(m.group(2))
    return out


def _finite(values: Sequence[float | None]) -> list[float]:
    return [v if v is not None and math.isfinite(v) and v > 0 else math.nan for v in values]


def plot_loss_curve(
    rows: Sequence[Mapping[str, Any]],
    seconds: Mapping[int, float],
    *,
    best_epoch: int,
    selection: str = "val",
    metric: str = "MSE of normalised δG",
    title: str = "",
) -> bytes:
    """The PNG bytes of the two-panel loss curve of metrics ``rows``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    epochs = [int(r["epoch"]) for r in rows]
    train = _finite([r.get("train_loss") for r in rows])
    val = _finite([r.get("val_loss") for r in rows])
    has_val = any(not math.isnan(v) for v in val)
    timed = bool(epochs) and all(e in seconds for e in epochs)
    wall: list[float] = []
    total = 0.0
    for e in epochs:
        total += seconds.get(e, math.nan)
        wall.append(total)

    fig = Figure(figsize=(11, 4.2), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes: Any = fig.subplots(1, 2, sharey=True)
    left, right = axes
    panels: list[tuple[Any, Sequence[float], str]] = [
        (left, epochs, "epoch"),
        (right, wall, "wall time of the training epochs [s]"),
    ]
    best_i = epochs.index(best_epoch) if best_epoch in epochs else None
    best_curve = val if has_val and selection != "train" else train
    for ax, xs, xlabel in panels:
        if ax is right and not timed:
            ax.text(0.5, 0.5, "no epoch timings in train.log", ha="center", transform=ax.transAxes)
            ax.set_xlabel(xlabel)
            continue
        ax.plot(xs, train, color="tab:blue", lw=1.4, label="train loss")
        if has_val:
            ax.plot(xs, val, color="tab:orange", lw=1.4, label=f"{selection} loss")
        if best_i is not None and not math.isnan(best_curve[best_i]):
            ax.axvline(xs[best_i], color="0.4", ls=":", lw=1)
            ax.plot(
                [xs[best_i]],
                [best_curve[best_i]],
                marker="*",
                ms=13,
                color="tab:red",
                ls="none",
                label=f"best on {selection} (epoch {best_epoch})",
            )
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.grid(True, which="both", alpha=0.25)
        ax.legend(loc="upper right", fontsize=9)
    left.set_ylabel(f"loss: {metric} [-] (log scale)")
    if title:
        fig.suptitle(title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})
    return buf.getvalue()


def write_loss_curve(
    run_dir: Path,
    *,
    best_epoch: int,
    selection: str = "val",
    metric: str = "MSE of normalised δG",
    title: str = "",
) -> Path:
    """Draw ``run_dir``'s metrics.jsonl and train.log timings into ``loss_curve.png``."""
    run_dir = Path(run_dir)
    path = run_dir / _METRICS
    try:
        rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    except (OSError, ValueError) as err:
        raise CorruptFileError(f"{path} cannot be read for the loss curve ({err}).") from err
    png = plot_loss_curve(
        rows,
        epoch_seconds(run_dir / _LOG),
        best_epoch=best_epoch,
        selection=selection,
        metric=metric,
        title=title or run_dir.name,
    )
    out = run_dir / LOSS_CURVE_NAME
    write_bytes_atomic(out, png, overwrite=True)
    return out
