"""Training data: split by sample id, export Arrow shards with a dataset card, version outputs.

The public names, importable from here (``from edopipe.datasets import export, split``):

- :func:`split` (writes a split file) and :func:`read_split`, :class:`SplitFile`;
- :func:`export` (writes the shards and the card) and :func:`read_card`, :class:`DatasetCard`;
- :func:`verify`, :func:`diff`, :func:`lineage`, :func:`version_id`, :class:`Manifest`.

The read side, which opens exports and split files and imports nothing of the episode store,
is :mod:`.card` (the card, its ids and the shard format), :mod:`.splitfile` and
:mod:`.provenance` (a card's lineage), over :mod:`edopipe.store.files` (file records) and
:mod:`edopipe.io.jsonio` (JSON, digests, content ids); code that must not load the episode
store (the trainer, evaluation) imports from those modules, not from this package, whose names
include the writers. The writers are :mod:`.splitter` and :mod:`.exporter` (with its steps
:mod:`.export_validate`, :mod:`.export_build`, :mod:`.export_write` and :mod:`.export_card`);
verify, diff and lineage of any version in a store are :mod:`.versions`; version ids and
manifests are :mod:`edopipe.store.ids` and :mod:`edopipe.store.manifest`. The names here are
loaded on first use, so importing the read side does not load the writers. The PyTorch side is
:mod:`edopipe.datasets.torchdata`; pipelines are :mod:`edopipe.pipeline.runner`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from edopipe.datasets.card import DatasetCard, read_card
    from edopipe.datasets.exporter import ExportResult, export
    from edopipe.datasets.provenance import Lineage, LineageStep
    from edopipe.datasets.splitfile import SplitFile, read_split
    from edopipe.datasets.splitter import SplitResult, split
    from edopipe.datasets.versions import DatasetDiff, diff, lineage, verify
    from edopipe.store.ids import version_id
    from edopipe.store.manifest import Manifest, write_manifest

__all__ = [
    "DatasetCard",
    "DatasetDiff",
    "ExportResult",
    "Lineage",
    "LineageStep",
    "Manifest",
    "SplitFile",
    "SplitResult",
    "diff",
    "export",
    "lineage",
    "read_card",
    "read_split",
    "split",
    "verify",
    "version_id",
    "write_manifest",
]


def __getattr__(name: str) -> Any:
    """Load a public name from the module that holds it, on first use."""
    if name in ("DatasetCard", "read_card"):
        from edopipe.datasets import card

        return _keep(name, getattr(card, name))
    if name in ("SplitFile", "read_split"):
        from edopipe.datasets import splitfile

        return _keep(name, getattr(splitfile, name))
    if name in ("ExportResult", "export"):
        from edopipe.datasets import exporter

        return _keep(name, getattr(exporter, name))
    if name in ("SplitResult", "split"):
        from edopipe.datasets import splitter

        return _keep(name, getattr(splitter, name))
    if name == "version_id":
        from edopipe.store import ids

        return _keep(name, ids.version_id)
    if name in ("Lineage", "LineageStep"):
        from edopipe.datasets import provenance

        return _keep(name, getattr(provenance, name))
    if name in ("Manifest", "write_manifest"):
        from edopipe.store import manifest

        return _keep(name, getattr(manifest, name))
    if name in __all__:
        from edopipe.datasets import versions

        return _keep(name, getattr(versions, name))
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _keep(name: str, value: Any) -> Any:
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
