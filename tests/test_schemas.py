"""The protobuf schemas: generated code is current, descriptors are self-contained."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from edopipe.io.descriptors import MESSAGE_TYPES, file_descriptor_set

ROOT = Path(__file__).resolve().parents[1]


def test_generated_code_matches_sources() -> None:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "schemas" / "generate.py"), "--check"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_descriptor_set_is_self_contained(name: str) -> None:
    fds = descriptor_pb2.FileDescriptorSet.FromString(file_descriptor_set(name))
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:  # dependencies come first
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
    assert cls().DESCRIPTOR.full_name == name


def test_point_cloud_is_exactly_foxglove() -> None:
    d = MESSAGE_TYPES["foxglove.PointCloud"].DESCRIPTOR
    assert [(f.name, f.number) for f in d.fields] == [
        ("timestamp", 1),
        ("frame_id", 2),
        ("pose", 3),
        ("point_stride", 4),
        ("fields", 5),
        ("data", 6),
    ]
