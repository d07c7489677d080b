"""Provenance: the chain of stages behind a dataset, as its card records it.

A card carries its lineage (the stages that made its episodes, the split, the export), so the
steps behind an export, or a model trained on it, are read from the card alone, without the
store or the episodes. :func:`edopipe.datasets.versions.lineage` adds what manifests and
episode metadata say.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

from edopipe.core.records import canonical_json
from edopipe.datasets.card import DatasetCard
from edopipe.io.jsonio import jsonable


class Origin(Enum):
    """Where a lineage step was read from."""

    MANIFEST = "manifest"
    CARD = "dataset card"
    SPLIT = "split file"
    EPISODES = "episode metadata"


@dataclass(frozen=True)
class LineageStep:
    """One stage in the chain that produced an output; ``folder`` is the store folder it was
    read from, where it is one on this machine (never written into any output)."""

    stage: str
    version_id: str | None
    params: Mapping[str, Any]
    inputs: tuple[str, ...] = ()
    origin: Origin = Origin.MANIFEST
    note: str = ""
    folder: Path | None = None

    def line(self) -> str:
        """One human-readable line."""
        vid = f" {self.version_id}" if self.version_id else ""
        shown = ", ".join(f"{k}={json.dumps(v)}" for k, v in sorted(self.params.items()))
        n = f", {len(self.inputs)} inputs" if self.inputs else ""
        note = f" ({self.note})" if self.note else ""
        return f"{self.stage}{vid} [{self.origin.value}{n}] {shown}{note}".rstrip()


@dataclass(frozen=True)
class Lineage:
    """The chain of stages that produced an output, upstream first."""

    path: str
    steps: tuple[LineageStep, ...]

    def lines(self) -> list[str]:
        """Human-readable lines, upstream first."""
        return [s.line() for s in self.steps]

    def stages(self) -> list[str]:
        """Stage names, upstream first."""
        return [s.stage for s in self.steps]

    def folders(self) -> dict[str, Path]:
        """The store folder of each stage read from a manifest on this machine; where a stage
        appears twice, the one nearest the output."""
        return {s.stage: s.folder for s in self.steps if s.folder is not None}


def card_steps(
    card: DatasetCard,
    done: set[tuple[str, str | None]] | None = None,
    *,
    include_self: bool = True,
) -> list[LineageStep]:
    """The steps a card records, upstream first: the episodes' stages, the split and (with
    ``include_self``) the export itself. Steps already in ``done`` are skipped, and added."""
    done = set() if done is None else done
    steps: list[LineageStep] = []
    lin = card.data["lineage"]
    for s in lin.get("stages", []):
        key = (str(s["stage"]), canonical_json(jsonable(s["params"])))
        if key in done:
            continue
        done.add(key)
        steps.append(
            LineageStep(
                s["stage"], None, s["params"], (), Origin.EPISODES, f"{s['episodes']} episodes"
            )
        )
    sp = lin["split"]
    if ("split", sp["id"]) not in done:
        done.add(("split", sp["id"]))
        steps.append(
            LineageStep(
                "split",
                sp["id"],
                {k: sp[k] for k in ("ratios", "seed", "options") if k in sp},
                (),
                Origin.CARD,
            )
        )
    if include_self:
        steps.append(
            LineageStep(
                "export",
                card.version_id,
                card.data["params"],
                tuple(e["file"] for e in lin["episodes"]),
                Origin.CARD,
            )
        )
    return steps
