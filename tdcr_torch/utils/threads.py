"""Threads by work size: small batches run on one thread.

A parallel region costs a fork/join of torch's OpenMP team. On a quiet machine that is a few
microseconds; on a shared one, where another process holds a core, a region waits for the
descheduled thread's next time slice, and a tiny batch spread over two threads runs several times
slower than on one (measured: ``scripts/bench_busy.py``). :func:`threads_for` lowers torch's
thread count (which the C kernels follow too: they take ``torch.get_num_threads()``) for the
duration of a call whose work is below ``min_work_per_thread`` items per thread; larger work keeps
every thread. The kinematics count work in integration points (batch × grid points).

The threshold is ``TDCR_MIN_WORK_PER_THREAD`` (default 8192 points; FK on both paper robots gains
from a second thread only from a few thousand points on a quiet machine). The one-call FK of the
C backend schedules its own blocks of configurations and takes every thread from two blocks on
(:meth:`tdcr_torch.robot.backends.CBackend.fk_threads`); ``torch.set_num_threads`` bounds it.
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from typing import Iterator

import torch

__all__ = ["threads_for", "thread_count", "min_work_per_thread"]


def min_work_per_thread() -> int:
    """Items per thread below which fewer threads are used (``TDCR_MIN_WORK_PER_THREAD``, default 8192)."""
    raw = os.environ.get("TDCR_MIN_WORK_PER_THREAD", "8192")
    n = _PARSED.get(raw)
    if n is None:  # parsed once per value: a single configuration's FK asks on every call
        try:
            n = int(raw)
        except ValueError:
            n = 0
        if n < 1:
            raise ValueError(f"TDCR_MIN_WORK_PER_THREAD: expected a whole number >= 1, got {raw!r}")
        _PARSED[raw] = n
    return n


_PARSED: dict[str, int] = {}


def thread_count(work: int) -> int:
    """``min(threads, work // min_work_per_thread())``, at least one: the threads a call with
    ``work`` items should use (for kernels that take a thread count instead of torch's)."""
    return max(1, min(torch.get_num_threads(), int(work) // min_work_per_thread()))


@contextmanager
def threads_for(work: int) -> Iterator[int]:
    """Run the block on :func:`thread_count` threads; yields the count used. Nested uses only
    ever lower the count."""
    cur = torch.get_num_threads()
    want = thread_count(work)
    if want >= cur:
        yield cur
        return
    torch.set_num_threads(want)
    try:
        yield want
    finally:
        torch.set_num_threads(cur)
