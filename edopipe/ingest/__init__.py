"""`edopipe ingest`: recordings (ROS bags, cloud folders, MCAP files) to canonical episodes.

The job is :func:`edopipe.ingest.run.ingest`; one module per recording format beside it."""

from edopipe.ingest.base import IngestOptions, SampleInfo, SourceKind
from edopipe.ingest.run import (
    IngestReport,
    detect,
    ingest,
    ingest_one,
    load_topic_map,
    sample_resolver,
)

__all__ = [
    "IngestOptions",
    "IngestReport",
    "SampleInfo",
    "SourceKind",
    "detect",
    "ingest",
    "ingest_one",
    "load_topic_map",
    "sample_resolver",
]
