"""torch's intra-op threads for a stretch of work, and how many CPUs this process may use.

On a small CPU one thread is fastest for per-op-bound work (the env's ORCA step, the training
minibatches), and every CPU for the network passes that batch many rows (SARL's look-ahead, a
planner's forecasts and plans over thousands of windows). :func:`torch_threads` sets the count for
one such stretch and restores the caller's after it, whatever happens inside.
"""
from __future__ import annotations

import contextlib
import os
from typing import Iterator

import torch

__all__ = ["cpu_count", "torch_threads"]


def cpu_count() -> int:
    """The CPUs this process may run on (its affinity, not the machine's count)."""
    return len(os.sched_getaffinity(0))


@contextlib.contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """``torch.set_num_threads(threads)`` inside the block, the caller's count after it (None: leave it).

    >>> before = torch.get_num_threads()
    >>> with torch_threads(1):
    ...     torch.get_num_threads()
    1
    >>> torch.get_num_threads() == before
    True
    """
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ValueError(f"threads must be an int >= 1 or None, got {threads!r}")
    before = torch.get_num_threads()
    try:
        if threads is not None:
            torch.set_num_threads(threads)
        yield
    finally:
        torch.set_num_threads(before)
