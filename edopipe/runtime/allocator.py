"""Process-wide settings that edopipe applies to the processes it runs.

glibc returns large freed blocks to the system by default, so the next array of that size
takes a page fault for every 4 KiB page it touches. edopipe's stages and training allocate and
free arrays of a few MB per episode or step; measured here, the default cost 2,600 faults per
``smooth-forces`` episode (about 4 of its 28 ms) and 1,700 per episode read. The CLI, the pool
workers and the trainer call :func:`tune_allocator`; scripts that use the library in their own
process can call it too.

:func:`log_console` is the one rich console that progress bars and log lines share.
"""

from __future__ import annotations

import ctypes
import logging
from functools import cache
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rich.console import Console

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


@cache
def tune_allocator() -> bool:
    """Keep freed memory inside the process for the next arrays (glibc only; once per process).

    Blocks below 64 MiB come from the heap instead of fresh mappings, and up to 1 GiB of freed
    heap is kept. Returns whether the setting took (False on other C libraries).
    """
    try:
        libc = ctypes.CDLL("libc.so.6")
        ok = libc.mallopt(_M_MMAP_THRESHOLD, 1 << 26) and libc.mallopt(_M_TRIM_THRESHOLD, 1 << 30)
    except (OSError, AttributeError):
        return False
    return bool(ok)


def log_console() -> Console:
    """The rich console the ``edopipe`` log records go to, else a new one on stderr.

    That is the console of a handler of the ``edopipe`` logger that prints through one (the
    command line's, :func:`edopipe.cli.output.configure_logging`, or rich's own
    ``RichHandler``). Every progress bar of the library draws on it, so a log line printed
    while a bar is live comes out whole above the bar.
    """
    from rich.console import Console

    for handler in logging.getLogger("edopipe").handlers:
        console = getattr(handler, "console", None)
        if isinstance(console, Console):
            return console
    return Console(stderr=True)
