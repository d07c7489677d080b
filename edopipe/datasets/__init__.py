"""Training data: split by sample id, export Arrow shards with a dataset card, version outputs.

- :mod:`edopipe.datasets.split`: :func:`split` and :func:`read_split`;
- :mod:`edopipe.datasets.export`: :func:`export` and :func:`read_card`;
- :mod:`edopipe.datasets.versioning`: :func:`version_id`, :class:`Manifest`, :func:`verify`,
  :func:`diff` and :func:`lineage`.

The PyTorch side is :mod:`edopipe.data`; pipelines are :mod:`edopipe.pipeline`.
"""

from __future__ import annotations

from edopipe.datasets.export import DatasetCard, ExportResult, export, read_card
from edopipe.datasets.split import SplitFile, SplitResult, read_split, split
from edopipe.datasets.versioning import (
    DatasetDiff,
    Lineage,
    LineageStep,
    Manifest,
    diff,
    lineage,
    verify,
    version_id,
    write_manifest,
)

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
