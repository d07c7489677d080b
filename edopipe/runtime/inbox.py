"""What a running task tells the driver before it returns: one inbox per executor.

A task's result reaches the driver when the task ends. A long task (a training run) also has
things to say while it runs, such as every checkpoint it writes, so that the driver can show
progress and resume after a crash, on nodes that share no disk with it. The queues are the
standard ones of each executor: a list in this process for the serial executor, a
``multiprocessing`` ``SimpleQueue`` that the pool's workers inherit at their start, and
``ray.util.queue.Queue`` (an actor) on Ray. What this module adds is one interface over them
(a picklable :class:`Tell` that a worker calls, and :meth:`Inbox.drain` on the driver, which
hands each message to the driver's callback in the driver's own thread) and the rule the
runners keep: they drain the inbox before they yield a task's result, so every message a task
sent before it returned has been handled by then. A worker's tell blocks until the message is
queued (the pool's pipe, the Ray actor's reply), which is what makes that rule hold.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

POLL_S = 0.25
"""How often a runner waiting for results drains the inbox (seconds)."""

_POOL_QUEUE: Any = None  # the pool's queue, in a pool worker (set by its initializer)


@dataclass(frozen=True)
class Told:
    """What a task's worker receives when the driver listens: the payload, and how to tell."""

    payload: Any
    tell: Callable[[Any], None]


class Inbox:
    """The driver's end: ``handle`` is called, in the driver's thread, with each message."""

    def __init__(self, handle: Callable[[Any], None]) -> None:
        self.handle = handle

    def tell(self) -> Callable[[Any], None]:
        """The callable a task is given to send a message (picklable for the executor)."""
        raise NotImplementedError

    def drain(self) -> None:
        """Handle every message queued so far."""

    def close(self) -> None:
        """Release the queue."""


class LocalInbox(Inbox):
    """The serial executor's: a message is handled as it is told."""

    def tell(self) -> Callable[[Any], None]:
        return self.handle


def _pool_tell(message: Any) -> None:
    """Send ``message`` from a pool worker through the queue its initializer kept."""
    if _POOL_QUEUE is None:
        raise RuntimeError("This process is not a worker of a pool that listens to its tasks.")
    _POOL_QUEUE.put(message)


def keep_pool_queue(queue: Any) -> None:
    """In a pool worker's initializer: keep the queue that :func:`_pool_tell` writes to."""
    global _POOL_QUEUE
    _POOL_QUEUE = queue


class PoolInbox(Inbox):
    """The process pool's: a ``SimpleQueue`` of the pool's context, inherited by each worker
    through the pool's initializer (a queue cannot travel with a task)."""

    def __init__(self, handle: Callable[[Any], None], ctx: Any) -> None:
        super().__init__(handle)
        self.queue = ctx.SimpleQueue()

    def tell(self) -> Callable[[Any], None]:
        return _pool_tell

    def drain(self) -> None:
        while not self.queue.empty():
            self.handle(self.queue.get())

    def close(self) -> None:
        self.queue.close()


@dataclass(frozen=True)
class _RayTell:
    queue: Any  # ray.util.queue.Queue

    def __call__(self, message: Any) -> None:
        self.queue.put(message)


class RayInbox(Inbox):
    """Ray's: a ``ray.util.queue.Queue`` actor (booking no CPU), made once Ray is up."""

    def __init__(self, handle: Callable[[Any], None]) -> None:
        super().__init__(handle)
        self.queue: Any = None

    def tell(self) -> Callable[[Any], None]:
        if self.queue is None:
            from ray.util.queue import Queue

            self.queue = Queue(actor_options={"num_cpus": 0})
        return _RayTell(self.queue)

    def drain(self) -> None:
        if self.queue is None:
            return
        while True:
            n = self.queue.qsize()
            if not n:
                return
            for message in self.queue.get_nowait_batch(n):
                self.handle(message)

    def close(self) -> None:
        if self.queue is not None:
            import contextlib

            with contextlib.suppress(Exception):  # Ray may be down already, and the actor too
                self.queue.shutdown()
            self.queue = None
