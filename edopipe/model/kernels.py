"""EDO-Net's one fast path: both passes of both modules from C++ on the CPU, built on first use.

Autograd through :meth:`~edopipe.model.edonet.ForwardModule.forward_autograd` and
:meth:`~edopipe.model.edonet.AdaptationModule.forward_autograd` is the reference, and the path on
CUDA and for every dtype but float32. For float32 CPU tensors, ``edge_kernels.cpp`` runs the
forward and the hand-written backward of g_θ and f_φ as ATen calls from C++, with the
message-passing edge block fused into one pass per direction. At batch 8 a step is mostly
per-operation overhead, several times lower from C++ than through autograd from Python;
``benchmarks/bench_model.py`` measures it against plain autograd and ``torch.compile`` (the
figures are in ``benchmarks/README.md``). The weights go to C++ by name
(``named_parameters()``), and the gradients come back by name.

The file is compiled with ``torch.utils.cpp_extension`` (g++ and ninja) into torch's extension
cache the first time a float32 CPU model runs, which takes about a minute once per machine.
Without a compiler, or with ``EDOPIPE_KERNELS=0``, autograd runs instead and gives the same
result to float32 rounding. Both the notice of that first build and the fallback are said
through this module's logger (the command line prints them on its stderr console).
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import torch
from torch import Tensor

log = logging.getLogger(__name__)

ENV = "EDOPIPE_KERNELS"
_SOURCE = Path(__file__).with_name("edge_kernels.cpp")
_state: dict[str, ModuleType | None] = {}


def _build() -> ModuleType | None:
    """Build (or load the cached build of) the kernels with torch's ``cpp_extension.load``.

    torch rebuilds an extension whose source path changed, so a second copy of edopipe (a
    wheel in another venv, a copy of the package) would compile the same source again, for a
    minute. The source is compiled from a copy at a path keyed by its digest, in torch's
    build root, so every copy of the same source shares one build."""
    import hashlib

    from torch.utils.cpp_extension import get_default_build_root, load

    code = _SOURCE.read_bytes()
    digest = hashlib.sha256(code).hexdigest()[:12]
    # Vector instructions only where this CPU has them; the capability is part of the name, so
    # a build cached in a home folder shared with other machines is reused only where it runs.
    capability = torch.backends.cpu.get_cpu_capability().lower()
    flags = ["-O3", "-mavx2", "-mfma"] if capability in ("avx2", "avx512") else ["-O3"]
    name = f"edopipe_edge_kernels_{digest}_{capability}"
    try:
        # one build per Python and torch, as torch's own default folder keeps them
        abi = f"py{sys.version_info.major}{sys.version_info.minor}_torch{torch.__version__}"
        build = Path(get_default_build_root()) / abi / name
        build.mkdir(parents=True, exist_ok=True)
        source = build / f"{name}.cpp"
        if not source.is_file() or source.read_bytes() != code:
            # a cache file, replaced whole (the model layer imports no edopipe.io)
            scratch = source.with_name(f".{source.name}.{os.getpid()}")
            scratch.write_bytes(code)
            os.replace(scratch, source)
        if not any(build.glob("*.so")):
            # The one long pause of a first run on a machine: say what it is.
            log.info("edopipe: building the CPU edge kernels (once per machine, about a minute)...")
        return load(
            name=name,
            sources=[str(source)],
            extra_cflags=flags,
            build_directory=str(build),
            verbose=False,
        )
    except Exception as err:  # no compiler, no ninja, no headers: fall back, say so once
        log.warning(
            "edopipe could not build its CPU edge kernels (%s: %s); training runs through "
            "autograd instead, slower at small batches. Install g++ and ninja, or set %s=0 to "
            "silence this.",
            type(err).__name__,
            err,
            ENV,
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
    """Run autograd instead of the C++ passes inside the block (tests, benchmarks)."""
    saved = dict(_state)
    _state["module"] = None
    try:
        yield
    finally:
        _state.clear()
        _state.update(saved)


def native(*tensors: Tensor) -> bool:
    """True when the C++ passes run: kernels built and every tensor float32 on the CPU."""
    ok = all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors)
    return ok and edge_kernels() is not None
