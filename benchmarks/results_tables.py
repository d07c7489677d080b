"""The result tables of docs/results.md, regenerated from what the pipelines wrote.

    python -m benchmarks.results_tables [STORE] [--pipeline NAME ...]
    python -m benchmarks.results_tables --crossval DIR NAME

For every pipeline with a ref in the store (``data/store`` unless given; by default
sim-paper-subset, sim-paper and real-bandage), the section of docs/results.md between
``<!-- results:NAME -->`` and ``<!-- /results:NAME -->`` is rewritten from the ``results.csv``
and ``probe.csv`` of the pipeline's last evaluate stage (with ``per_cloth.csv``, where it was
written, to compare EDO-Net with a floor on the cloths the floor scores): the forward table
beside the paper's figures (test MSE ×10⁻³, mean ± std across the test cloths, the seed std in
brackets), Bandage2Lifting, inverse dynamics, the probe of z against T, and every target of
the adaptation module's issue as met or missed, with its size. For a pipeline read through the
simulated camera, or run on a sample set of ``samples real``, the table also gets the sensor's
noise floor (:mod:`benchmarks.noise_floor`, a second measurement of every test cloth: about
3 s per simulated episode, some 6 min for a real set of 40 textiles), and the targets the most
NC / EDO-Net can be beside it. Sections of pipelines the store has no ref for are left as they
are. With ``--crossval DIR NAME``, the section ``crossval-NAME`` is rewritten instead from the
cross-validation in DIR (``edopipe crossval``): every row pooled over all the samples, each
tested once, and the targets on those pooled scores. The prose around the sections (what was
run, on which machine, how long it took) is written by hand.
"""

from __future__ import annotations

import csv
import json
import math
import sys
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

from benchmarks.noise_floor import NoiseFloor, noise_floor
from edopipe.evaluate.crossval import Pooled
from edopipe.pipeline.crossval import read_crossval

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results.md"
PIPELINES = ("sim-paper-subset", "sim-paper", "real-bandage")
MODELS = ("NC", "EDO1", "EDO-Net", "OS", "OF")
PROBE_T = (1, 2, 5, 10, 20, 30)

# The paper's Table II, test MSE ×10⁻³ (full grid, exact simulated observations; real column
# on 40 textiles in bandage).
PAPER = {
    "bandage": {"NC": 29.60, "EDO1": 0.260, "EDO-Net": 0.151, "OS": 0.992, "OF": 0.122},
    "lift": {"NC": 6.585, "EDO1": 0.171, "EDO-Net": 0.102, "OS": 0.321, "OF": 0.081},
    "real": {"NC": 59.37, "EDO1": 3.046, "EDO-Net": 1.481},
}


@dataclass(frozen=True)
class Row:
    """One row of an evaluation's results.csv: a model or floor in a table and environment."""

    table: str
    label: str
    env: str
    mean: float
    std: float
    seeds: int
    seed_std: float | None
    samples: int
    samples_of: int | None
    per_cloth: tuple[tuple[str, float], ...] = ()  # from per_cloth.csv, where it was written

    def on(self, cloths: Sequence[str]) -> float | None:
        """The mean over ``cloths`` of this row's per-cloth MSEs; None unless it scored all."""
        per = dict(self.per_cloth)
        if not cloths or any(c not in per for c in cloths):
            return None
        return sum(per[c] for c in cloths) / len(cloths)


@dataclass(frozen=True)
class Results:
    """What one evaluate stage wrote: its rows (the seed aggregate where there is one) and
    the probe's unseen MSE of each model, environment and T, averaged over seeds."""

    rows: dict[tuple[str, str, str], Row]
    probe: dict[tuple[str, str, int], float]
    # (label, env, T, parameter) -> the unseen MSE of that parameter, where probe.csv has it
    probe_each: dict[tuple[str, str, int, str], float] = field(default_factory=dict)

    def get(self, table: str, label: str, env: str) -> Row | None:
        return self.rows.get((table, label, env))

    def envs(self, table: str) -> list[str]:
        return sorted({e for t, _, e in self.rows if t == table})


def _float(text: str) -> float | None:
    return float(text) if text not in ("", None) else None


def load(store: Path, pipeline: str) -> Results | None:
    """The results of ``pipeline``'s last evaluate stage in ``store``, or None without a ref."""
    ref = store / "refs" / f"{pipeline}.json"
    if not ref.is_file():
        return None
    stages = json.loads(ref.read_text())["stages"]
    out = store / next(s["path"] for s in stages if s["stage"] == "evaluate")
    rows: dict[tuple[str, str, str], Row] = {}
    runs: dict[tuple[str, str, str], str] = {}  # the run (or runs joined) each row is
    with (out / "results.csv").open(newline="") as f:
        for r in csv.DictReader(f):
            row = Row(
                r["table"],
                r["label"],
                r["env"],
                float(r["mean"]),
                float(r["std"] or 0.0),
                int(r["seeds"] or 1),
                _float(r["seed_std"]),
                int(r["samples"]),
                int(r["samples_of"]) if r["samples_of"] else None,
            )
            key = (row.table, row.label, row.env)
            if key not in rows or row.seeds > rows[key].seeds:  # the seed aggregate wins
                rows[key] = row
                runs[key] = r["run"]
    per_cloth = out / "per_cloth.csv"
    if per_cloth.is_file():  # written by evaluations since per-cloth scores were added
        cloths: dict[tuple[str, str, str], list[tuple[str, float]]] = defaultdict(list)
        with per_cloth.open(newline="") as f:
            for r in csv.DictReader(f):
                key = (r["table"], r["label"], r["env"])
                if key in runs and r["run"] == runs[key]:
                    cloths[key].append((r["sample_id"], float(r["mse"])))
        rows = {k: replace(v, per_cloth=tuple(cloths.get(k, ()))) for k, v in rows.items()}
    sums: dict[tuple[str, str, int], list[float]] = defaultdict(list)
    each: dict[tuple[str, str, int, str], list[float]] = defaultdict(list)
    probe = out / "probe.csv"
    if probe.is_file():
        with probe.open(newline="") as f:
            for r in csv.DictReader(f):
                key = (r["label"], r["env"], int(r["T"]))
                sums[key].append(float(r["unseen"]))
                for col, value in r.items():
                    name = col.removeprefix("unseen_")
                    if name != col and name not in ("samples", "of") and value not in ("", None):
                        each[(*key, name)].append(float(value))
    return Results(
        rows,
        {k: sum(v) / len(v) for k, v in sums.items()},
        {k: sum(v) / len(v) for k, v in each.items()},
    )


def _cell(row: Row | None, scale: float = 1e3) -> str:
    if row is None:
        return "–"
    text = f"{row.mean * scale:.3f} ± {row.std * scale:.3f}"
    if row.seeds > 1 and row.seed_std is not None:
        text += f" (± {row.seed_std * scale:.3f})"
    if row.samples_of is not None and row.samples < row.samples_of:
        text += f" ({row.samples} of {row.samples_of})"
    return text


NOISE_LABEL = "floor: sensor noise: half the MSE of two measurements of each G_t"


def forward_table(res: Results, real: bool, noise: NoiseFloor | None = None) -> list[str]:
    """The forward-model table (Table II) with the paper's column beside each environment,
    and the noise floor's row when it was measured."""
    envs = res.envs("generalisation")
    head = "| Model |" + "".join(f" {e} | paper |" for e in envs)
    lines = [head, "|---|" + "---:|---:|" * len(envs)]
    labels = [m for m in MODELS if any(res.get("generalisation", m, e) for e in envs)]
    floors = [lab for t, lab, _ in res.rows if t == "generalisation" and lab.startswith("floor")]
    labels += list(dict.fromkeys(floors))  # in the order the evaluation wrote them
    for label in labels:
        cells = []
        for e in envs:
            paper = PAPER["real" if real else e].get(label)
            cells += [
                _cell(res.get("generalisation", label, e)),
                "" if paper is None else f"{paper:g}",
            ]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    if noise is not None:
        cells = []
        for e in envs:
            m, sd = noise.mean.get(e), noise.std.get(e)
            cells += ["–" if m is None or sd is None else f"{m * 1e3:.3f} ± {sd * 1e3:.3f}", ""]
        lines.append(f"| {NOISE_LABEL} | " + " | ".join(cells) + " |")
    return lines


def _mean(res: Results, table: str, label: str, env: str) -> float | None:
    row = res.get(table, label, env)
    return None if row is None else row.mean


def summary_lines(res: Results) -> list[str]:
    """Bandage2Lifting, inverse dynamics and the probe, one paragraph each."""
    out = []
    b2l = {lab: r.mean for (t, lab, e), r in res.rows.items() if t == "bandage2lifting"}
    if b2l:
        shown = ", ".join(f"{lab} {v * 1e3:.3f}" for lab, v in b2l.items() if "floor" not in lab)
        out.append(f"Bandage2Lifting (lift, f_φ from bandage, frozen; ×10⁻³): {shown}.")
    inv = {lab: r.mean for (t, lab, e), r in res.rows.items() if t == "inverse"}
    if inv:
        shown = ", ".join(f"{lab} {v:.3f}" for lab, v in inv.items())
        out.append(f"Inverse dynamics (bandage, normalised action MSE): {shown}.")
    for env in sorted({e for lab, e, _ in res.probe if lab == "EDO-Net"}):
        ts = [t for t in PROBE_T if ("EDO-Net", env, t) in res.probe]
        shown = ", ".join(f"{res.probe[('EDO-Net', env, t)]:.3f}" for t in ts)
        names = sorted({n for lab, e, _, n in res.probe_each if lab == "EDO-Net" and e == env})
        per = "".join(
            f"; {n}: "
            + ", ".join(f"{res.probe_each.get(('EDO-Net', env, t, n), math.nan):.3f}" for t in ts)
            for n in names
        )
        out.append(
            f"Probe of the parameters from z (EDO-Net, unseen cloths, mean over seeds), {env}, "
            f"T = {', '.join(map(str, ts))}: {shown}{per}."
        )
    return out


def _ratio(text: str, value: float | None, target: float, at_least: bool) -> str:
    if value is None:
        return f"{text}: not measured"
    ok = value >= target if at_least else value <= target
    bound = "≥" if at_least else "≤"
    return f"{text}: {'met' if ok else 'missed'} ({value:.2f}×, target {bound} {target:g}×)"


def targets(res: Results, real: bool, noise: NoiseFloor | None = None) -> list[str]:
    """Every target of the adaptation module's issue this run measures, met or missed; beside
    NC / EDO-Net and EDO1 / EDO-Net, the most each can be when no model scores below the noise
    floor, and EDO1 / OF: how much better than one observation a model told both parameters
    exactly is (a z that knew them would gain about that over EDO1)."""
    out = []
    g = "generalisation"
    for env in res.envs(g):
        nc, edo = _mean(res, g, "NC", env), _mean(res, g, "EDO-Net", env)
        floor = None if noise is None else noise.mean.get(env)
        if nc is not None and floor:
            out.append(
                f"{env}: the most NC / EDO-Net can be, NC / the noise floor: {nc / floor:.2f}×"
            )
        edo1, of = _mean(res, g, "EDO1", env), _mean(res, g, "OF", env)
        if edo1 is not None and floor and not real:
            out.append(
                f"{env}: the most EDO1 / EDO-Net can be, EDO1 / the noise floor: "
                f"{edo1 / floor:.2f}×"
            )
        if edo1 is not None and of and not real:
            out.append(
                f"{env}: what both true parameters gain over one observation, EDO1 / OF: "
                f"{edo1 / of:.2f}×"
            )
        if real:
            floors = [
                r
                for (t, lab, e), r in res.rows.items()
                if t == g and e == env and lab.startswith("floor")
            ]
            out.append(_ratio(f"{env}: NC / EDO-Net", nc / edo if nc and edo else None, 5, True))
            if edo1 is not None and edo:
                paper = PAPER["real"]["EDO1"] / PAPER["real"]["EDO-Net"]
                out.append(
                    f"{env}: EDO1 / EDO-Net: {edo1 / edo:.2f}× (no target; the paper's real "
                    f"column: {paper:.2f}×)"
                )
            edo_row = res.get(g, "EDO-Net", env)
            if edo_row is not None and floors:
                out.append(_below_floors(env, edo_row, floors))
            continue
        out.append(_ratio(f"{env}: NC / EDO-Net", nc / edo if nc and edo else None, 40, True))
        out.append(
            _ratio(f"{env}: EDO1 / EDO-Net", edo1 / edo if edo1 and edo else None, 1.5, True)
        )
        out.append(_ratio(f"{env}: EDO-Net / OF", edo / of if edo and of else None, 1.3, False))
        probe = [res.probe.get(("EDO-Net", env, t)) for t in PROBE_T]
        if all(p is not None for p in probe):
            vals = [p for p in probe if p is not None]
            worst = max(vals[k] / min(vals[:k]) for k in range(1, len(vals)))
            ok = vals[-1] < vals[0] and worst <= 1.5
            out.append(
                f"{env}: probe lower at T = 30 than at T = 1, no T 1.5× worse than the best "
                f"smaller T: {'met' if ok else 'missed'} (T = 30 / T = 1: "
                f"{vals[-1] / vals[0]:.2f}×, worst step {worst:.2f}×)"
            )
    b = "bandage2lifting"
    nc, edo = _mean(res, b, "NC", "lift"), _mean(res, b, "EDO-Net", "lift")
    if nc is not None and edo is not None:
        out.append(_ratio("Bandage2Lifting: NC / EDO-Net", nc / edo, 10, True))
    i = "inverse"
    oi, edo = _mean(res, i, "OI", "bandage"), _mean(res, i, "EDO-Net", "bandage")
    floor = next(
        (r.mean for (t, lab, e), r in res.rows.items() if t == i and "by parameters" in lab), None
    )
    if oi is not None and edo is not None and floor is not None:
        ok = oi < floor and edo < floor
        out.append(
            f"inverse: OI and EDO-Net below the nearest-by-parameters floor: "
            f"{'met' if ok else 'missed'} ({oi:.3f} and {edo:.3f} against {floor:.3f})"
        )
        out.append(_ratio("inverse: EDO-Net / OI", edo / oi, 1.5, False))
    return out


def _below_floors(env: str, edo: Row, floors: Sequence[Row]) -> str:
    """EDO-Net below every floor, each compared on the cloths it scores: a floor by parameters
    cannot score a cloth without them, so EDO-Net's mean is then taken over the same cloths
    (from per_cloth.csv; over every cloth where that file is missing). The line gives EDO-Net's
    MSE over each floor's."""
    parts = []
    ratios = []
    for f in floors:
        matched = edo.on([c for c, _ in f.per_cloth]) if f.samples_of is not None else None
        ratio = (edo.mean if matched is None else matched) / f.mean
        ratios.append(ratio)
        where = "" if matched is None else f" on the {f.samples} of {f.samples_of} cloths it scores"
        parts.append(f"{ratio:.2f}× {f.label.removeprefix('floor: ')}{where}")
    verdict = "met" if max(ratios) < 1 else "missed"
    return (
        f"{env}: EDO-Net below every floor, each on the cloths it scores: {verdict} "
        f"(EDO-Net / floor: {'; '.join(parts)})"
    )


def section(res: Results, real: bool, noise: NoiseFloor | None = None) -> str:
    """The generated part of one pipeline's results."""
    lines = forward_table(res, real, noise)
    lines += ["", *(f"- {line}" for line in summary_lines(res)), "", "Against the targets:"]
    lines += [f"- {t}" for t in targets(res, real, noise)]
    return "\n".join(lines)


def pooled_results(pooled: Pooled) -> Results:
    """A cross-validation's pooled rows as the rows of one evaluation, so that its section is
    drawn and judged as a pipeline's is (a row's samples are then every sample of the set)."""
    rows = {}
    for r in pooled.rows:
        n = len(r.per_cloth)
        rows[(r.table, r.label, r.env)] = Row(
            r.table,
            r.label,
            r.env,
            r.mean,
            r.std,
            len(r.seed_means) or 1,
            r.seed_std,
            n,
            r.of if n < r.of else None,
            r.per_cloth,
        )
    return Results(rows, {})


def crossval_section(pooled: Pooled, real: bool) -> str:
    """The generated part of a cross-validation's results (``edopipe crossval``): the forward
    table over every sample, the targets on it, and each fold's NC / EDO-Net."""
    res = pooled_results(pooled)
    lines = [*forward_table(res, real), "", "Against the targets, over every sample:"]
    for env in res.envs("generalisation"):
        nc = pooled.get("generalisation", "NC", env)
        edo = res.get("generalisation", "EDO-Net", env)
        edo_row = pooled.get("generalisation", "EDO-Net", env)
        if nc is None or edo is None or edo_row is None:
            continue
        target = 5.0 if real else 40.0
        lines.append(f"- {_ratio(f'{env}: NC / EDO-Net', nc.mean / edo.mean, target, True)}")
        per_fold = ", ".join(
            f"{a / b:.2f}×"
            for a, b in zip(nc.fold_means, edo_row.fold_means, strict=True)
            if a is not None and b is not None
        )
        lines.append(f"- {env}: NC / EDO-Net in each fold: {per_fold}")
        floors = [
            r
            for (t, label, e), r in res.rows.items()
            if (t, e) == ("generalisation", env) and label.startswith("floor")
        ]
        lines.append(f"- {_below_floors(env, edo, floors)}")
    return "\n".join(lines)


def rewrite(text: str, name: str, body: str) -> str:
    """``text`` with the section of pipeline ``name`` replaced by ``body``."""
    begin, end = f"<!-- results:{name} -->", f"<!-- /results:{name} -->"
    start, stop = text.index(begin) + len(begin), text.index(end)
    return text[:start] + "\n" + body + "\n" + text[stop:]


def main(argv: list[str]) -> int:
    args = list(argv)
    if "--crossval" in args:  # --crossval DIR NAME: the section crossval-NAME from DIR
        k = args.index("--crossval")
        folder, name = Path(args[k + 1]), args[k + 2]
        body = crossval_section(read_crossval(folder), real=name.startswith("real"))
        text = rewrite(RESULTS.read_text(encoding="utf-8"), f"crossval-{name}", body)
        RESULTS.write_text(text, encoding="utf-8")
        print(f"docs/results.md: crossval-{name} regenerated from {folder}")
        return 0
    names: list[str] = []
    while "--pipeline" in args:
        k = args.index("--pipeline")
        names.append(args[k + 1])
        del args[k : k + 2]
    store = Path(args[0]) if args else ROOT / "data" / "store"
    text = RESULTS.read_text(encoding="utf-8")
    for name in names or PIPELINES:
        res = load(store, name)
        if res is None:
            print(f"docs/results.md: {name} left as it is (no ref in {store})")
            continue
        noise = noise_floor(store, name)
        text = rewrite(text, name, section(res, real=name.startswith("real"), noise=noise))
        print(f"docs/results.md: {name} regenerated from {store}")
    RESULTS.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
