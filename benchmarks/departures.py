"""The figures of the README's "Departures from the paper", from what the scripts measured.

    python -m benchmarks.departures [STORE] [--bench DIR]

The README's prose about each departure is written by hand; every figure in it sits between
``<!-- departures:NAME -->`` and ``<!-- /departures:NAME -->`` and is rewritten here from:

- ``sensors``: the camera graphs' error against the mesh, from the dataset card of the store's
  last ``sim-paper-subset`` export (``STORE``, default ``data/store``);
- ``observations``: ``ablation.json`` of ``benchmarks.ablation_observations`` (the observation
  rules and T sampling, val split) under ``DIR/ablation-graphs`` (``DIR``: ``data/bench``);
- ``inputs``: ``ablation-inputs.json`` of the same script's inputs study, under
  ``DIR/ablation-inputs``;
- ``schedule``: ``bench_schedule.json`` of ``benchmarks.bench_schedule`` under ``DIR``;
- ``delta-scale``: ``ablation-scale.json`` of the same script's δG scale study, under
  ``DIR/ablation-scale``;
- ``real-split``: the split counts of the store's last ``real-bandage`` export;
- ``real-observations``: ``ablation-real.json`` of the same script's real study (the
  observation rules on ``real-bandage``'s export, val split), under ``DIR/ablation-real``,
  against the rule that ``pipelines/real-bandage.toml`` trains with.

A block whose source is missing is left as it is, and the script says so.
"""

from __future__ import annotations

import json
import statistics
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
REAL_PIPELINE = ROOT / "pipelines" / "real-bandage.toml"
ENVS = ("bandage", "lift")
CHOSEN_RULE = "EDO-Net, first, T fixed 5"  # the paper's O_1 .. O_T
DRAWN_RULE = "EDO-Net, even, T drawn 1..30"
CHOSEN_INPUTS = "EDO-Net, global, graphs only"


def _card(store: Path, pipeline: str) -> dict[str, Any] | None:
    ref = store / "refs" / f"{pipeline}.json"
    if not ref.is_file():
        return None
    stages = json.loads(ref.read_text())["stages"]
    path = store / next(s["path"] for s in stages if s["stage"] == "export") / "dataset.json"
    return json.loads(path.read_text()) if path.is_file() else None


def _json(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.is_file() else None


def _mean(values: list[float]) -> float:
    return statistics.fmean(values)


def sensors(card: Mapping[str, Any]) -> str:
    """The camera graphs' error against the mesh, from an export card."""
    e = card["sensors"]["graph_error_mm"]
    share = 100 * e["invalid_nodes"] / (e["invalid_nodes"] + e["nodes"])
    return (
        f"on sim-paper-subset the camera graphs' valid nodes are {e['mean']:.2f} mm from the "
        f"mesh on average (max {e['max']:.0f} mm), and the {share:.0f} % of the nodes placed "
        f"from their neighbours (next bullet) {e['invalid_mean']:.1f} mm"
    )


def _env_means(fig: Mapping[str, Any], key: str) -> dict[str, float]:
    return {e: _mean(v) for e, v in fig["val_mse"][key].items()}


def _pct(a: float, b: float) -> str:
    return f"{100 * (a / b - 1):+.0f} %"


def observations(figures: Mapping[str, Any]) -> str:
    """How the paper's observation rule fares against the other rules and a T drawn per
    batch, on val, from the ablation's figures."""
    fig = figures["rig"]
    chosen = _env_means(fig, CHOSEN_RULE)
    edo_rows = [k for k in fig["val_mse"] if k.startswith("EDO-Net")]
    parts = []
    for env in ENVS:
        best_key = min(edo_rows, key=lambda k: _mean(fig["val_mse"][k][env]))
        best = _mean(fig["val_mse"][best_key][env])
        parts.append(
            f"in {env} the paper's rule is {_pct(chosen[env], best)} against the best row "
            f"({best_key.removeprefix('EDO-Net, ')})"
        )
    for key, what in ((CHOSEN_RULE, "the paper's rule"), (DRAWN_RULE, "even, T drawn")):
        probe = fig["probe"].get(key)
        if probe:
            ts = sorted(probe, key=int)
            shown = ", ".join(f"{_mean(probe[t]):.2f}" for t in ts)
            parts.append(f"the probe of z for T = {', '.join(ts)} is {shown} with {what}")
    edo1 = _env_means(fig, "EDO1, first observation")
    parts.append(
        "EDO1 / EDO-Net is " + " and ".join(f"{edo1[e] / chosen[e]:.2f}× in {e}" for e in ENVS)
    )
    return "; ".join(parts) + f" (val, mean of {len(fig['seeds'])} seeds)"


def inputs(figures: Mapping[str, Any]) -> str:
    """What f_φ's inputs do, on val, from the inputs study's figures."""
    fig = figures["rig"]
    chosen = _env_means(fig, CHOSEN_INPUTS)
    paper = _env_means(fig, "EDO-Net, global, graphs and wrenches")
    per_node = _env_means(fig, "EDO-Net, per-node, graphs only")
    nc, of = _env_means(fig, "NC"), _env_means(fig, "OF")
    edo1 = _env_means(fig, "EDO1, global, graphs only")
    parts = []
    for env in ENVS:
        parts.append(
            f"{env}: EDO-Net {1e3 * chosen[env]:.3f} with the graphs alone against "
            f"{1e3 * paper[env]:.3f} with the wrenches too, per-node scale "
            f"{_pct(per_node[env], chosen[env])}, EDO1 {1e3 * edo1[env]:.3f}, OF "
            f"{1e3 * of[env]:.3f}, NC {1e3 * nc[env]:.3f}"
        )
    return "; ".join(parts) + f" (val MSE ×10⁻³, mean of {len(fig['seeds'])} seeds)"


def delta_scale(figures: Mapping[str, Any]) -> str:
    """What the export's δG scale does to the separation of the models, on val, from the scale
    study's figures (one export per scale, each with its noise floor)."""
    parts = []
    for label in ("per-axis", "isotropic"):
        fig = figures.get(label)
        if fig is None:
            continue
        nc, edo = _env_means(fig, "NC"), _env_means(fig, "EDO-Net")
        edo1 = _env_means(fig, "EDO1")
        floor = fig.get("noise_floor", {})
        cells = []
        for env in ENVS:
            bound = (
                f", at most {nc[env] / floor[env]:.1f}× by its noise floor" if env in floor else ""
            )
            cells.append(
                f"{env} NC / EDO-Net {nc[env] / edo[env]:.2f}×{bound}, EDO1 / EDO-Net "
                f"{edo1[env] / edo[env]:.2f}×"
            )
        parts.append(f"with the {label} scale " + "; ".join(cells))
    spread = next(iter(figures.values())).get("delta_std")
    if spread:
        axes = [
            f"{env} " + ", ".join(f"{1e3 * v:.1f}" for v in spread[env]) + " mm" for env in ENVS
        ]
        parts.insert(0, "the train δG's std along x, y, z is " + " and ".join(axes))
    seeds = len(next(iter(figures.values()))["seeds"])
    return "; ".join(parts) + f" (val, mean of {seeds} seeds)"


def schedule(fig: Mapping[str, Any]) -> str:
    """How much longer training and other schedules gain, on val, from bench_schedule."""
    runs = fig["runs"]
    budgets = sorted({r["budget"] for r in runs})
    short = [r for r in runs if r["budget"] == budgets[0]]
    long = [r for r in runs if r["budget"] == budgets[-1]]
    base = min(r["val"] for r in short)
    gain = 100 * (1 - min(r["val"] for r in long) / base)
    spread = max(
        100 * (max(r["val"] for r in group) / min(r["val"] for r in group) - 1)
        for group in ([r for r in runs if r["budget"] == b] for b in budgets)
    )
    return (
        f"{long[0]['epochs']} epochs gain {gain:.1f} % of val error over {short[0]['epochs']}, "
        f"and constant, cosine and onecycle stay within {spread:.1f} % of each other"
    )


RULE_WORDS = {
    "first": "the first 5 observations",
    "even-end": "5 evenly spaced ending at the last",
    "even": "5 evenly spaced over the whole pull",
}


def pipeline_rule(pipeline: Path) -> str:
    """The observation rule a pipeline's train stage declares (the trainer's default if none)."""
    from edopipe.pipeline.file import load_pipeline
    from edopipe.train.params import train_default

    params = next(d.params for d in load_pipeline(pipeline).stages if d.stage == "train")
    return str(params.get("explore_sampling", train_default("explore_sampling")))


def real_observations(figures: Mapping[str, Any], rule: str) -> str:
    """How each observation rule fares on the real textiles' val split, and what the rule the
    real pipeline reads gains over the paper's first T."""
    fig = figures["real-bandage"]
    env = next(iter(fig["val_mse"]["NC"]))
    mse = {k: _mean(v[env]) for k, v in fig["val_mse"].items()}
    rows = [
        f"{1e3 * mse[f'EDO-Net, {r}, T fixed 5']:.1f} with {words}"
        for r, words in RULE_WORDS.items()
        if f"EDO-Net, {r}, T fixed 5" in mse
    ]
    edo1 = [
        f"{1e3 * mse[k]:.1f} {what}"
        for k, what in (
            ("EDO1, first observation", "at rest"),
            ("EDO1, last observation", "fully pulled"),
        )
        if k in mse
    ]
    chosen, paper = mse[f"EDO-Net, {rule}, T fixed 5"], mse["EDO-Net, first, T fixed 5"]
    text = (
        f"on the val textiles EDO-Net's {env} MSE ×10⁻³ is " + ", ".join(rows)
        + f" (NC {1e3 * mse['NC']:.1f}; EDO1 " + " and ".join(edo1) + "); "
        + f"real-bandage reads {RULE_WORDS[rule]}: NC / EDO-Net {mse['NC'] / chosen:.2f}× "
        + f"against {mse['NC'] / paper:.2f}× with the first 5"
    )  # fmt: skip
    return text + f" (val, mean of {len(fig['seeds'])} seeds)"


def real_split(card: Mapping[str, Any]) -> str:
    """The real-bandage split's textile counts."""
    counts = [card["splits"][s]["counts"]["samples"] for s in ("train", "val", "test")]
    return " / ".join(map(str, counts)) + " textiles"


def rewrite(text: str, name: str, body: str) -> str:
    """``text`` with the block ``name`` replaced by ``body`` (kept on its line)."""
    begin, end = f"<!-- departures:{name} -->", f"<!-- /departures:{name} -->"
    start, stop = text.index(begin) + len(begin), text.index(end)
    return text[:start] + body + text[stop:]


def main(argv: list[str]) -> int:
    args = list(argv)
    bench = ROOT / "data" / "bench"
    if "--bench" in args:
        k = args.index("--bench")
        bench = Path(args[k + 1])
        del args[k : k + 2]
    store = Path(args[0]) if args else ROOT / "data" / "store"
    sources: dict[str, tuple[Any, Callable[[Any], str]]] = {
        "sensors": (_card(store, "sim-paper-subset"), sensors),
        "observations": (_json(bench / "ablation-graphs" / "ablation.json"), observations),
        "inputs": (_json(bench / "ablation-inputs" / "ablation-inputs.json"), inputs),
        "schedule": (_json(bench / "bench_schedule.json"), schedule),
        "delta-scale": (_json(bench / "ablation-scale" / "ablation-scale.json"), delta_scale),
        "real-split": (_card(store, "real-bandage"), real_split),
        "real-observations": (
            _json(bench / "ablation-real" / "ablation-real.json"),
            lambda fig: real_observations(fig, pipeline_rule(REAL_PIPELINE)),
        ),
    }
    text = README.read_text(encoding="utf-8")
    for name, (data, make) in sources.items():
        if data is None:
            print(f"README.md: departures:{name} left as it is (its source is missing)")
            continue
        text = rewrite(text, name, make(data))
        print(f"README.md: departures:{name} regenerated")
    README.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
