"""Process-wide settings."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")
def test_allocator_tuning_takes_and_stops_page_faults_on_reused_arrays() -> None:
    # In a fresh process, rounds of arrays of 0.25-4 MB, as a stage allocates per episode:
    # glibc's default gives the freed memory back after each round and faults on every page
    # again; after tuning it keeps the memory and reuses it.
    code = """
import resource, sys
import numpy as np
from edopipe.runtime.allocator import tune_allocator
def faults():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(10):
        arrays = [np.ones((k % 16 + 1) << 18, np.uint8) for k in range(40)]
        del arrays
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
default = faults()
assert tune_allocator() is True and tune_allocator() is True
faults()
print(default, faults())
"""
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    default, tuned = map(int, out.stdout.split())
    assert default > 10_000, f"glibc's default faulted only {default} times"
    assert tuned < 100, f"{tuned} page faults after tuning (default {default})"
