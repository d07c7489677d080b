"""Lineage of a run: the dataset's chain, from its card, then the training step.

The trainer sees only the export: a run's dataset lineage is what the dataset card carries (the
stages recorded in its episodes, the split, the export itself), never a walk of the store.
:func:`run_lineage` reads it back from ``run.json``, after the lineage of an init run.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from edopipe.datasets.card import DatasetCard
from edopipe.datasets.provenance import Lineage, LineageStep, Origin, card_steps
from edopipe.io.jsonio import jsonable
from edopipe.train.runs import RUN_CARD_NAME, read_run_card
from edopipe.train.schedule import DEFAULT_SCHEDULE

__all__ = ["dataset_lineage", "run_lineage"]


def dataset_lineage(card: DatasetCard) -> list[dict[str, Any]]:
    """The card's chain (:func:`edopipe.datasets.provenance.card_steps`: the episodes' stages,
    the split, the export) as the plain data ``run.json`` keeps under ``dataset.lineage``."""
    return [
        {
            "stage": s.stage,
            "version_id": s.version_id,
            "params": jsonable(s.params),
            "inputs": len(s.inputs),
            "origin": s.origin.value,
            "note": s.note,
        }
        for s in card_steps(card)
    ]


def run_lineage(run_dir: Path) -> Lineage:
    """Dataset -> model: the dataset's chain (and an init run's), then this training step."""
    run_dir = Path(run_dir)
    steps: list[LineageStep] = []
    seen: set[tuple[str, str | None]] = set()
    _run_steps(run_dir, steps, seen, depth=0)
    return Lineage(run_dir.name, tuple(steps))


def _run_steps(
    run_dir: Path, steps: list[LineageStep], seen: set[tuple[str, str | None]], depth: int
) -> None:
    card = read_run_card(run_dir)
    init = card["config"].get("init_from")
    if init and depth < 8:
        rel = card.get("init_from_path")
        up = (run_dir / rel) if rel else None
        if up is not None and (up / RUN_CARD_NAME).is_file():
            _run_steps(up, steps, seen, depth + 1)
        elif ("train", init.get("run_id")) not in seen:
            seen.add(("train", init.get("run_id")))
            steps.append(
                LineageStep("train", init.get("run_id"), {}, note="init run not found any more")
            )
    for s in card["dataset"].get("lineage", []):
        key = (str(s["stage"]), s.get("version_id") or json.dumps(s.get("params"), sort_keys=True))
        if key in seen:
            continue
        seen.add(key)
        origin = Origin(s.get("origin", Origin.CARD.value))
        steps.append(
            LineageStep(s["stage"], s.get("version_id"), s["params"], (), origin, s["note"])
        )
    cfg = card["config"]
    params = {
        k: cfg[k]
        for k in ("variant", "env", "T", "epochs", "batch_size", "lr", "weight_decay", "seed")
    }
    params["schedule"] = cfg.get("schedule", DEFAULT_SCHEDULE)  # run cards before 1.2: none
    params["warmup_epochs"] = cfg.get("warmup_epochs", 0)
    params["inverse"] = cfg["inverse"]
    if init:
        params["init_from"] = init.get("run_id")
        params["freeze_adaptation"] = cfg["freeze_adaptation"]
    seen.add(("train", card["run_id"]))
    note = f"best epoch {card['metrics']['best_epoch']} on {card['selection']['split']} loss"
    steps.append(
        LineageStep(
            "train", card["run_id"], params, (card["dataset"]["version_id"],), Origin.CARD, note
        )
    )
