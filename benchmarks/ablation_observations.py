"""Which exploratory observations EDO-Net should read, and how: ablations scored on val only.

    python -m benchmarks.ablation_observations LABEL=EXPORT [LABEL=EXPORT ...]
    EDOPIPE_ABLATION_STUDY=inputs python -m benchmarks.ablation_observations LABEL=EXPORT

Each ``EXPORT`` is an export folder (``dataset.json`` and shards), e.g. the exports of
``pipelines/sim-paper-subset.toml`` with the rig's sensor model and without it; ``LABEL`` names
it in the table (``rig``, ``exact``). For every export, observation rule
(:class:`edopipe.train.ObservationRule`: first, even-end, even) and T sampling (fixed at T = 5,
or drawn per batch on 1 .. 30), EDO-Net trains on bandage and on lift through
:func:`edopipe.train.train`, as a pipeline's train stage does; EDO1 trains once per distinct
single observation (the rest state, which first and even give at T = 1, or the fully pulled
state of even-end). Every run's best checkpoint is chosen on the val loss and scored on the
**val** split by :func:`edopipe.evaluate.evaluate` (MSE of the normalised δG per cloth, mean
over cloths, at T = 5), with the probe of the parameters from z refitted on the train cloths and
scored on the val cloths for T in 1, 2, 5, 10, 20, 30. The test split is never read.

``EDOPIPE_ABLATION_STUDY=inputs`` studies f_φ's inputs instead, at the trainer's default
observation rule and T sampling (the paper's: the first T = 5): the observed graphs at the
export's per-axis scale or standardised per node (``explore_scale``), with or without the
observed wrenches (``explore_forces``), for EDO-Net and EDO1 alike; NC and OF train beside
them, on the same seeds, as the bounds of what any z can do.

``EDOPIPE_ABLATION_STUDY=scale`` studies how the export scales δG (``export --delta-scale``):
given one export per scale (``per-axis=EXPORT isotropic=EXPORT``, folders of a store, so that
their simulation can be found), EDO-Net, EDO1, OF and NC train at the trainer's defaults on the
same seeds, and the sensor's noise floor of each export's val split is measured
(:func:`benchmarks.noise_floor.export_noise_floor`): the most any model can gain over NC in
that export's units.

``EDOPIPE_ABLATION_STUDY=real`` asks the observations study's question of a real export (e.g.
``real-bandage``'s): in the export's own interaction environments, EDO-Net under each
observation rule and EDO1 under each distinct single observation, with NC beside them on the
same seeds, trained with the warm-up a pipeline's train stage gets by default (5 % of the
epochs) rather than the simulated studies' 1 epoch.

Environment: ``EDOPIPE_ABLATION_EPOCHS`` (default 25), ``EDOPIPE_ABLATION_SEEDS`` (default 0),
``EDOPIPE_ABLATION_WORKERS`` (default 2, one torch thread each), ``EDOPIPE_ABLATION_OUT``
(default ``data/bench/ablation``; runs already finished there are reused),
``EDOPIPE_ABLATION_RULES`` and ``EDOPIPE_ABLATION_SAMPLING`` (comma-separated subsets). The
schedule is sim-paper's: cosine after a 1-epoch warm-up, batch 8, lr 1e-3. It prints one
Markdown table per export and writes them to ``<out>/ablation.md`` (``ablation-inputs.md``,
``ablation-scale.md``, ``ablation-real.md``), and every figure to ``<out>/ablation.json``
(``ablation-inputs.json``, ``ablation-scale.json``, ``ablation-real.json``): per export
label, config and environment the val MSE of each seed, and per config and T the probe of
each seed, which ``benchmarks.departures`` quotes in the
README. The tables also replace those of
benchmarks/README.md between ``<!-- ablation:observations -->`` (``ablation:inputs``,
``ablation:scale``, ``ablation:real``) and its closing marker.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import statistics
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from benchmarks.common import BENCH_README, write_block
from edopipe.train.params import train_default

ENVS = ("bandage", "lift")
PROBE_T = (1, 2, 5, 10, 20, 30)


@dataclass(frozen=True)
class Job:
    """One training run of the ablation."""

    export: Path
    out_dir: Path
    variant: str
    env: str
    rule: str
    sampling: str
    seed: int
    epochs: int
    # the inputs study sets both; the observations study reads the trainer's defaults
    explore_scale: str = str(train_default("explore_scale"))
    explore_forces: bool = bool(train_default("explore_forces"))
    warmup_epochs: int | None = 1  # None: the trainer's default, as a pipeline's train stage


def _train(job: Job) -> Path:
    import torch

    from edopipe.train.loop import train
    from edopipe.train.runs import RUN_CARD_NAME

    torch.set_num_threads(1)
    if not (job.out_dir / RUN_CARD_NAME).is_file():
        train(
            job.export,
            job.out_dir,
            variant=job.variant,
            env=job.env,
            epochs=job.epochs,
            batch_size=8,
            lr=1e-3,
            weight_decay=1e-5,
            schedule="cosine",
            warmup_epochs=job.warmup_epochs,
            seed=job.seed,
            device="cpu",
            explore_sampling=job.rule,
            T_sampling=job.sampling,
            explore_scale=job.explore_scale,
            explore_forces=job.explore_forces,
            progress=False,
        )
    return job.out_dir


def export_envs(export: Path) -> tuple[str, ...]:
    """The interaction environments an export holds, in the order of :data:`ENVS`."""
    card = json.loads((Path(export) / "dataset.json").read_text())
    held = card["statistics"]["by_environment"]
    return tuple(e for e in ENVS if e in held) or tuple(sorted(held))


def _jobs(label: str, export: Path, out: Path, epochs: int, seeds: Sequence[int]) -> list[Job]:
    rules = os.environ.get("EDOPIPE_ABLATION_RULES", "first,even-end,even").split(",")
    modes = os.environ.get("EDOPIPE_ABLATION_SAMPLING", "fixed,uniform").split(",")
    jobs = []
    for seed in seeds:
        for env in ENVS:
            for rule in rules:
                for mode in modes:
                    name = f"{label}/edo-{rule}-{mode}-{env}-s{seed}"
                    jobs.append(Job(export, out / name, "EDO", env, rule, mode, seed, epochs))
            for rule in dict.fromkeys("even-end" if r == "even-end" else "first" for r in rules):
                name = f"{label}/edo1-{rule}-{env}-s{seed}"
                jobs.append(Job(export, out / name, "EDO1", env, rule, "fixed", seed, epochs))
    return jobs


def _real_jobs(label: str, export: Path, out: Path, epochs: int, seeds: Sequence[int]) -> list[Job]:
    """The observations study on a real export: its own environments, NC beside, the default
    warm-up; T sampling fixed unless ``EDOPIPE_ABLATION_SAMPLING`` says otherwise."""
    rules = os.environ.get("EDOPIPE_ABLATION_RULES", "first,even-end,even").split(",")
    modes = os.environ.get("EDOPIPE_ABLATION_SAMPLING", "fixed").split(",")
    singles = dict.fromkeys("even-end" if r == "even-end" else "first" for r in rules)
    jobs = []
    for seed, env in ((s, e) for s in seeds for e in export_envs(export)):
        where = f"{label}/real/{{}}-{env}-s{seed}"
        specs = [
            *((f"edo-{r}-{m}", "EDO", r, m) for r in rules for m in modes),
            *((f"edo1-{r}", "EDO1", r, "fixed") for r in singles),
            ("nc", "NC", RULE, MODE),
        ]
        for name, variant, rule, mode in specs:
            path = out / where.format(name)
            jobs.append(
                Job(export, path, variant, env, rule, mode, seed, epochs, warmup_epochs=None)
            )
    return jobs


# The inputs study's observations: the trainer's defaults
RULE = str(train_default("explore_sampling"))
MODE = str(train_default("T_sampling"))
# f_φ's inputs of the inputs study: (explore_scale, explore_forces)
INPUTS = (("global", True), ("per-node", True), ("global", False), ("per-node", False))


def _input_jobs(
    label: str, export: Path, out: Path, epochs: int, seeds: Sequence[int]
) -> list[Job]:
    jobs = []
    for seed in seeds:
        for env in ENVS:
            for scale, forces in INPUTS:
                tag = f"{scale}-{'forces' if forces else 'graphs'}"
                for variant in ("EDO", "EDO1"):
                    name = f"{label}/inputs/{variant.lower()}-{tag}-{env}-s{seed}"
                    jobs.append(
                        Job(
                            export,
                            out / name,
                            variant,
                            env,
                            RULE,
                            MODE,
                            seed,
                            epochs,
                            scale,
                            forces,
                        )
                    )
            for variant in ("NC", "OF"):
                name = f"{label}/inputs/{variant.lower()}-{env}-s{seed}"
                jobs.append(Job(export, out / name, variant, env, RULE, MODE, seed, epochs))
    return jobs


def _scale_jobs(
    label: str, export: Path, out: Path, epochs: int, seeds: Sequence[int]
) -> list[Job]:
    """The δG scale study: the forward models at the trainer's defaults on one export."""
    jobs = []
    for seed in seeds:
        for env in ENVS:
            for variant in ("EDO", "EDO1", "OF", "NC"):
                name = f"{label}/scale/{variant.lower()}-{env}-s{seed}"
                jobs.append(Job(export, out / name, variant, env, RULE, MODE, seed, epochs))
    return jobs


def _config_key(job: Job) -> str:
    if job.variant == "NC":
        return "NC"
    if "/scale/" in str(job.out_dir):
        return {"EDO": "EDO-Net"}.get(job.variant, job.variant)
    if "/inputs/" in str(job.out_dir):
        if job.variant in ("NC", "OF"):
            return job.variant
        name = "EDO-Net" if job.variant == "EDO" else "EDO1"
        reads = "graphs and wrenches" if job.explore_forces else "graphs only"
        return f"{name}, {job.explore_scale}, {reads}"
    if job.variant == "EDO1":
        return f"EDO1, {'last observation' if job.rule == 'even-end' else 'first observation'}"
    return f"EDO-Net, {job.rule}, T {'drawn 1..30' if job.sampling == 'uniform' else 'fixed 5'}"


def _score(jobs: Sequence[Job], out: Path) -> tuple[dict[str, dict[str, list[float]]], dict]:
    """Val MSE per config and env (one value per seed), and the val probe per config and T."""
    from edopipe.evaluate.run import evaluate

    report = evaluate(
        [j.out_dir for j in jobs],
        out / "val-report",
        split="val",
        probe_T=PROBE_T,
        probe_epochs=300,
        device="cpu",
    )
    by_run = {j.out_dir.name: j for j in jobs}
    mse: dict[str, dict[str, list[float]]] = {}
    for row in report.rows:
        job = by_run.get(row.run)
        if row.table != "generalisation" or job is None:
            continue
        mse.setdefault(_config_key(job), {}).setdefault(job.env, []).append(row.mean)
    probe: dict[str, dict[int, list[float]]] = {}
    for pr in report.probe:
        job = by_run.get(pr.run)
        if job is not None:
            probe.setdefault(_config_key(job), {}).setdefault(pr.T, []).append(pr.unseen)
    return mse, probe


def _table(
    label: str, mse: dict, probe: dict, floor: dict | None = None, envs: Sequence[str] = ENVS
) -> str:
    both = "mean of both envs" if len(envs) > 1 else envs[0]
    lines = [
        f"**{label}** (val split; MSE of normalised δG ×10⁻³ at T = 5, mean over seeds "
        f"(± seed std); probe: unseen val MSE of the normalised parameters from z, {both})",
        "",
        "| model, observations | "
        + " | ".join(envs)
        + " | probe T = "
        + ", ".join(map(str, PROBE_T))
        + " |",
        "|---|" + "---:|" * len(envs) + "---|",
    ]
    order = {"EDO-Net": 0, "EDO1": 1, "OF": 2, "NC": 3}
    for key in sorted(mse, key=lambda k: (order.get(k.split(",")[0], 4), k)):
        cells = [_cell(mse[key].get(e)) for e in envs]
        pr = probe.get(key, {})
        ps = ", ".join(f"{statistics.fmean(pr[t]):.4f}" for t in PROBE_T if t in pr)
        lines.append(f"| {key} | {' | '.join(cells)} | {ps} |")
    if floor:
        cells = [f"{1e3 * floor[e]:.3f}" if e in floor else "" for e in envs]
        lines.append(f"| floor: sensor noise | {' | '.join(cells)} |  |")
    return "\n".join(lines) + "\n"


def _cell(values: Sequence[float] | None) -> str:
    """Mean ×10⁻³ of the seeds' values, with their std where there are several."""
    if not values:
        return ""
    mean = f"{1e3 * statistics.fmean(values):.3f}"
    return mean if len(values) < 2 else f"{mean} ± {1e3 * statistics.stdev(values):.3f}"


def main(argv: Sequence[str]) -> int:
    if not argv:
        print(__doc__, file=sys.stderr)
        return 2
    out = Path(os.environ.get("EDOPIPE_ABLATION_OUT", "data/bench/ablation"))
    epochs = int(os.environ.get("EDOPIPE_ABLATION_EPOCHS", "25"))
    seeds = [int(s) for s in os.environ.get("EDOPIPE_ABLATION_SEEDS", "0").split(",")]
    workers = int(os.environ.get("EDOPIPE_ABLATION_WORKERS", "2"))
    tables = []
    figures: dict[str, dict] = {}
    study = os.environ.get("EDOPIPE_ABLATION_STUDY", "observations")
    for arg in argv:
        label, _, export = arg.partition("=")
        make = {"inputs": _input_jobs, "scale": _scale_jobs, "real": _real_jobs}.get(study, _jobs)
        jobs = make(label, Path(export), out, epochs, seeds)
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            for done in pool.map(_train, jobs):
                print(f"trained {done}", file=sys.stderr, flush=True)
        mse, probe = _score(jobs, out / label)
        floor, spread = None, None
        if study == "scale":  # what the sensor's randomness leaves, in this export's units
            from benchmarks.noise_floor import export_noise_floor

            measured = export_noise_floor(Path(export), "val")
            floor = dict(measured.mean) if measured is not None else None
            card = json.loads((Path(export) / "dataset.json").read_text())
            spread = {  # the train δG's std per axis [m], what the scale is made of
                e: card["statistics"]["by_environment"][e]["delta"]["std"] for e in ENVS
            }
        envs = export_envs(Path(export)) if study == "real" else ENVS
        tables.append(_table(label, mse, probe, floor, envs))
        figures[label] = {
            "epochs": epochs,
            "seeds": seeds,
            "val_mse": mse,
            "probe": {k: {str(t): v for t, v in pr.items()} for k, pr in probe.items()},
            **({"noise_floor": floor} if floor else {}),
            **({"delta_std": spread} if study == "scale" else {}),
        }
        print(tables[-1], flush=True)
    out.mkdir(parents=True, exist_ok=True)
    name = "ablation.md" if study == "observations" else f"ablation-{study}.md"
    (out / name).write_text("\n".join(tables))
    (out / name.replace(".md", ".json")).write_text(json.dumps(figures, indent=1, sort_keys=True))
    write_block(BENCH_README, f"ablation:{study}", "\n".join(tables))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
