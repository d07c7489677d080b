"""CPU kernels for EDO-Net's training step, built on first use.

``edge_kernels.cpp`` holds two things. First, fused kernels for the message-passing edge block:
gather, three additions, ReLU and per-order sums, then the masked gradient, scatter and sums of
the backward. As torch operations, each of these makes a pass over the (K, V, B * H) edge
tensors; the kernels do each direction in one pass. Second, the forward and backward passes of
both modules (g_θ and f_φ), written as the same ATen calls as :mod:`edopipe.model.edonet`'s
Python functions. At batch 8 a step is mostly per-operation overhead, which is several times
lower from C++ than from Python.

The file is compiled with ``torch.utils.cpp_extension`` (g++ and ninja) into torch's extension
cache the first time a float32 CPU model runs, which takes about a minute once per machine.
Without a compiler, or with ``EDOPIPE_KERNELS=0``, the torch operations in
:mod:`edopipe.model.edonet` run instead and give the same result to float32 rounding.
"""

from __future__ import annotations

import contextlib
import os
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import torch
from torch import Tensor

ENV = "EDOPIPE_KERNELS"
_SOURCE = Path(__file__).with_name("edge_kernels.cpp")
_state: dict[str, ModuleType | None] = {}


def _build() -> ModuleType | None:
    import hashlib

    from torch.utils.cpp_extension import load

    digest = hashlib.sha256(_SOURCE.read_bytes()).hexdigest()[:12]
    # Vector instructions only where this CPU has them; the capability is part of the name, so
    # a build cached in a home folder shared with other machines is reused only where it runs.
    capability = torch.backends.cpu.get_cpu_capability().lower()
    flags = ["-O3", "-mavx2", "-mfma"] if capability in ("avx2", "avx512") else ["-O3"]
    name = f"edopipe_edge_kernels_{digest}_{capability}"
    try:
        from torch.utils.cpp_extension import _get_build_directory

        if not any(Path(_get_build_directory(name, verbose=False)).glob("*.so")):
            # The one long pause of a first run on a machine: say what it is.
            print(
                "edopipe: building the CPU edge kernels (once per machine, about a minute)...",
                file=sys.stderr,
                flush=True,
            )
    except Exception:  # a private torch helper: the notice is optional
        pass
    try:
        return load(
            name=name,
            sources=[str(_SOURCE)],
            extra_cflags=flags,
            verbose=False,
        )
    except Exception as err:  # no compiler, no ninja, no headers: fall back, say so once
        warnings.warn(
            f"edopipe could not build its CPU edge kernels ({type(err).__name__}: {err}); "
            f"training runs on plain torch operations instead, slower at small batches. "
            f"Install g++ and ninja, or set {ENV}=0 to silence this.",
            RuntimeWarning,
            stacklevel=3,
        )
        return None


def edge_kernels() -> ModuleType | None:
    """The compiled kernels, or None when disabled or unavailable (built once per process)."""
    if "module" not in _state:
        enabled = os.environ.get(ENV, "1").strip().lower() not in ("0", "false", "no", "off")
        _state["module"] = _build() if enabled else None
    return _state["module"]


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Run the torch operations instead of the kernels inside the block (tests, benchmarks)."""
    saved = dict(_state)
    _state["module"] = None
    try:
        yield
    finally:
        _state.clear()
        _state.update(saved)


def usable(*tensors: Tensor) -> bool:
    """True when the C++ passes apply: float32 CPU tensors (of any layout)."""
    return all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors)
