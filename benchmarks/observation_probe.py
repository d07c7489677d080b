"""How much the exploration observations themselves tell about a cloth's parameters, per T.

    python -m benchmarks.observation_probe EXPORT [TRAIN_DIR] [--split val] [--write LABEL]
        [--rule RULE ...] [--per-parameter]

The probe of the evaluation (paper Sec. VI-B) asks how well the parameters can be decoded from
z after T observations. This script asks the same of the observations before f_φ: a ridge
regression from the first T observed graphs of a cloth (normalised as the trainer reads them,
flattened, T x V x 3 numbers) to its normalised parameters, fitted on the train cloths and
scored on ``--split`` (val by default: nothing here is chosen on test; ``--split loo``
leaves each train and val cloth out in turn and fits on the others, for a set whose val
split is too small to read a trend, such as the 4 val textiles of real-bandage). Where a
train stage's folder is given, the z of each of its forward EDO, EDO1 and OS runs is probed by
the same ridge, so the two rows differ only in what is read: what the pull shows, and what z
keeps of it.

The ridge's penalty is chosen per T by 5-fold cross-validation over the train cloths (folds
drawn with seed 0), the features standardised on the train cloths. The MLP of the paper's probe
is not used here: with one feature per observed coordinate (up to 5,760) and 115 train cloths
it fits the train cloths exactly, and a linear map with a chosen penalty is the estimate that
does not. Ridge regression is written out (a solve per penalty) because the project depends on
no learning library that has it; numpy's ``lstsq`` has no penalty.

The observations follow the trainer's rule (``explore_sampling``, the first T of the pull by
default); ``--rule`` (repeatable) names others, one row each. ``--per-parameter`` adds, for
each rule, a row per parameter of the observed graphs' probe (its MSE alone), which shows
which property the observations reveal at which T. ``--write LABEL`` puts the table into
``benchmarks/README.md``, between the markers ``probe:LABEL``.
"""

from __future__ import annotations

import statistics
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import BENCH_README, write_block

PROBE_T = (1, 2, 5, 10, 20, 30)
ALPHAS = np.logspace(-3, 5, 17)
FOLDS = 5


def _ridge_fit(x: np.ndarray, y: np.ndarray, alpha: float) -> tuple[np.ndarray, ...]:
    """Standardise x on itself, centre y, and solve (X'X + alpha I) W = X'Y."""
    mu, sd = x.mean(0), x.std(0)
    sd = np.where(sd > 1e-9, sd, 1.0)
    xs = (x - mu) / sd
    y_mean = y.mean(0)
    if xs.shape[1] > xs.shape[0]:  # the kernel form: n x n instead of d x d
        k = xs @ xs.T
        w = xs.T @ np.linalg.solve(k + alpha * np.eye(len(k)), y - y_mean)
    else:
        w = np.linalg.solve(xs.T @ xs + alpha * np.eye(xs.shape[1]), xs.T @ (y - y_mean))
    return mu, sd, w, y_mean


def _ridge_predict(fit: tuple[np.ndarray, ...], x: np.ndarray) -> np.ndarray:
    mu, sd, w, y_mean = fit
    return np.asarray(((x - mu) / sd) @ w + y_mean)


def ridge_probe(
    x_train: np.ndarray, y_train: np.ndarray, x_eval: np.ndarray, y_eval: np.ndarray
) -> tuple[float, np.ndarray, float]:
    """The eval MSE (mean and per output) of a ridge fitted on the train rows, with its penalty
    chosen by 5-fold cross-validation over those rows; and the penalty."""
    n = len(x_train)
    order = np.random.default_rng(0).permutation(n)
    folds = np.array_split(order, min(FOLDS, n))
    cv = []
    for alpha in ALPHAS:
        err = 0.0
        for hold in folds:
            keep = np.setdiff1d(order, hold)
            fit = _ridge_fit(x_train[keep], y_train[keep], alpha)
            err += float(((_ridge_predict(fit, x_train[hold]) - y_train[hold]) ** 2).sum())
        cv.append(err)
    alpha = float(ALPHAS[int(np.argmin(cv))])
    pred = _ridge_predict(_ridge_fit(x_train, y_train, alpha), x_eval)
    per = ((pred - y_eval) ** 2).mean(0)
    return float(per.mean()), per, alpha


def leave_one_out(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per output, the MSE of each row predicted by a ridge fitted on the others (penalty
    chosen by :func:`ridge_probe`'s cross-validation among them), and of the others' mean."""
    probe = np.zeros(y.shape[1])
    for i in range(len(x)):
        rest = np.arange(len(x)) != i
        probe += ridge_probe(x[rest], y[rest], x[i : i + 1], y[i : i + 1])[1]
    return probe / len(x), loo_baseline(y)


def loo_baseline(y: np.ndarray) -> np.ndarray:
    """Per output, the MSE of each row predicted by the mean of the others."""
    n = len(y)
    rest_means = (y.sum(0) - y) / (n - 1)
    return ((rest_means - y) ** 2).mean(0)


def _targets(split: Any, mean: Any, std: Any, keep: Any) -> np.ndarray:
    """The split's parameters of the rows in ``keep``, normalised by the train (mean, std)."""
    return np.asarray(((split.params.double()[keep] - mean.double()) / std.double()).numpy())


def observation_rows(
    export: Path, split: str, rules: Sequence[str], per_parameter: bool = False
) -> dict[str, dict[int, float]]:
    """The probe of the observed graphs per T under each rule (and, with ``per_parameter``,
    per parameter), and the mean prediction's MSE, on ``split``; ``split = "loo"``: each of
    the train and val cloths left out in turn (the test cloths are never read)."""
    from edopipe.datasets.card import read_card
    from edopipe.datasets.shards import model_param_names
    from edopipe.datasets.torchdata import load_split
    from edopipe.train.device import param_statistics
    from edopipe.train.groundtruth import complete
    from edopipe.train.params import exploration_indices

    card = read_card(export)
    mean, std = param_statistics(card)
    loo = split == "loo"
    tr, ev = load_split(export, "train"), load_split(export, "val" if loo else split)
    names = list(model_param_names(card))
    rows: dict[str, dict[int, float]] = {}
    keep_tr, keep_ev = complete(tr.params), complete(ev.params)
    y_tr = _targets(tr, mean, std, keep_tr)
    y_ev = _targets(ev, mean, std, keep_ev)
    length = tr.explore_graphs.shape[1]
    n_tr, n_ev = int(keep_tr.sum()), int(keep_ev.sum())
    base = (
        loo_baseline(np.concatenate([y_tr, y_ev])) if loo else ((y_ev - y_tr.mean(0)) ** 2).mean(0)
    )
    for rule in rules:
        which = "observed graphs" if len(rules) == 1 else f"observed graphs, {rule}"
        for t in (t for t in PROBE_T if t <= length):
            idx = list(exploration_indices(length, t, rule))
            x_tr = tr.explore_graphs[keep_tr][:, idx].reshape(n_tr, -1).double().numpy()
            x_ev = ev.explore_graphs[keep_ev][:, idx].reshape(n_ev, -1).double().numpy()
            if loo:
                per = leave_one_out(np.concatenate([x_tr, x_ev]), np.concatenate([y_tr, y_ev]))[0]
            else:
                per = ridge_probe(x_tr, y_tr, x_ev, y_ev)[1]
            rows.setdefault(which, {})[t] = float(per.mean())
            for k, name in enumerate(names if per_parameter else ()):
                rows.setdefault(f"{which}: {name} alone", {})[t] = float(per[k])
    rows["the train cloths' mean"] = {t: float(base.mean()) for t in PROBE_T if t <= length}
    for k, name in enumerate(names if per_parameter else ()):
        rows[f"the train cloths' mean: {name} alone"] = {
            t: float(base[k]) for t in PROBE_T if t <= length
        }
    return rows


def z_rows(train_dir: Path, export: Path, split: str) -> dict[str, dict[int, list[float]]]:
    """The same probe on the z of every forward EDO, EDO1 and OS run (one value per seed)."""
    import torch

    from edopipe.evaluate.probe import probe_inputs
    from edopipe.evaluate.scoring import Data, Run, find_dataset, run_role
    from edopipe.train.config import display_name
    from edopipe.train.runs import RUN_CARD_NAME, load_run

    cpu = torch.device("cpu")
    data = Data(cpu)
    out: dict[str, dict[int, list[float]]] = {}
    for run_dir in sorted(p.parent for p in train_dir.glob(f"*/{RUN_CARD_NAME}")):
        loaded = load_run(run_dir, device=cpu)
        run = Run(loaded, find_dataset(run_dir, loaded.card, [export]), run_role(loaded))
        if run.role != "generalisation" or not run.cfg.variant.uses_observations:
            continue
        length = data.length(run.dataset_dir)
        label = f"z of {display_name(run.cfg.variant)}, {run.env}"
        ts = [1] if run.cfg.variant.value == "EDO1" else [t for t in PROBE_T if t <= length]
        for t in ts:
            (z_tr, y_tr), (z_ev, y_ev) = probe_inputs(run, data, split, t).values()
            fit = ridge_probe(*(v.double().numpy() for v in (z_tr, y_tr, z_ev, y_ev)))
            out.setdefault(label, {}).setdefault(t, []).append(fit[0])
        print(f"probed {run_dir.name}", file=sys.stderr, flush=True)
    return out


def table(
    label: str | None,
    export: Path,
    split: str,
    obs: dict[str, dict[int, float]],
    zs: dict[str, dict[int, list[float]]],
) -> str:
    name = f"**{label}**, export {export.name}" if label else f"**export {export.name}**"
    how = (
        "each train and val cloth left out in turn; MSE of the normalised parameters from a "
        "ridge regression fitted on the others"
        if split == "loo"
        else f"{split} split; MSE of the normalised parameters from a ridge regression fitted "
        "on the train cloths; z rows: mean over seeds"
    )
    lines = [
        f"{name} ({how})",
        "",
        "| what is read | " + " | ".join(f"T = {t}" for t in PROBE_T) + " |",
        "|---|" + "---:|" * len(PROBE_T),
    ]
    for name, by_t in [
        *obs.items(),
        *((k, {t: statistics.fmean(v) for t, v in d.items()}) for k, d in sorted(zs.items())),
    ]:
        cells = [f"{by_t[t]:.3f}" if t in by_t else "" for t in PROBE_T]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str]) -> int:
    args = [a for a in argv if not a.startswith("--")]
    if not args:
        print(__doc__, file=sys.stderr)
        return 2
    split, label = "val", None
    if "--split" in argv:
        split = argv[argv.index("--split") + 1]
        args.remove(split)
    if "--write" in argv:
        label = argv[argv.index("--write") + 1]
        args.remove(label)
    rules = [argv[k + 1] for k, a in enumerate(argv) if a == "--rule"]
    for rule in rules:
        args.remove(rule)
    if split == "loo" and len(args) > 1:
        print("--split loo probes the observations only; give no TRAIN_DIR.", file=sys.stderr)
        return 2
    from edopipe.train.params import train_default

    rules = rules or [str(train_default("explore_sampling"))]
    export = Path(args[0])
    obs = observation_rows(export, split, rules, "--per-parameter" in argv)
    zs = z_rows(Path(args[1]), export, split) if len(args) > 1 else {}
    text = table(label, export, split, obs, zs)
    print(text)
    if label is not None:
        write_block(BENCH_README, f"probe:{label}", text)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
