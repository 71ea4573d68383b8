"""Worker threads shared by the compiled kernels (ray chunks, the reader's mesh batches).

The kernels release the GIL (``uberbake.jit``: ``nogil=True``), Embree and numpy's loops do too,
so independent pieces of one job run on a small shared thread pool while the calling thread
waits. Results never depend on the thread count: every piece writes only its own outputs.
"""
from __future__ import annotations

import os
import threading
from collections import deque
from concurrent.futures import ThreadPoolExecutor

__all__ = ["work_threads", "ordered_map"]

_PREFIX = "uberbake-worker"


def work_threads() -> int:
    """Threads the kernels use: ``UBERBAKE_THREADS`` if set (>= 1), else the CPUs this
    process may run on (at most 8: each thread holds one chunk's temporaries)."""
    env = os.environ.get("UBERBAKE_THREADS", "").strip()
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            pass
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    return max(1, min(8, n))


_POOLS: dict = {}
_POOLS_LOCK = threading.Lock()


def _pool(threads: int) -> ThreadPoolExecutor:
    with _POOLS_LOCK:
        p = _POOLS.get(threads)
        if p is None:
            p = _POOLS[threads] = ThreadPoolExecutor(max_workers=threads, thread_name_prefix=_PREFIX)
        return p


def ordered_map(fn, jobs, threads: int | None = None):
    """Yield ``fn(job)`` for each job of the iterable ``jobs``, in job order.

    With ``threads`` > 1 (default ``work_threads()``) up to ``threads + 1`` jobs run at once on
    a shared thread pool, so one chunk's numpy work overlaps another chunk's Embree trace;
    ``jobs`` itself is consumed in the calling thread, in order (draw random numbers there, or
    give every job its own stream, and results stay bit-identical to ``threads=1``). The caller
    must not share mutable state between jobs: each ``fn(job)`` writes only its own outputs.
    An exception in a job is raised here, at that job's turn.
    """
    threads = work_threads() if threads is None else max(1, int(threads))
    if threads == 1 or threading.current_thread().name.startswith(_PREFIX):
        for j in jobs:                    # serial (and never nest pools: a worker would wait on itself)
            yield fn(j)
        return
    pool = _pool(threads)
    pending: deque = deque()
    try:
        for j in jobs:
            pending.append(pool.submit(fn, j))
            if len(pending) > threads:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    finally:
        for f in pending:                 # generator closed early or a job failed
            f.cancel()
        for f in pending:
            if not f.cancelled():
                f.exception()             # wait: the caller's arrays must outlive the job
