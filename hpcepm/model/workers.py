"""Threads of one engine process: numba's pool (sparse steps) and a small pool for the FFT path.

Neither changes a bit of any result: work is split into chunks fixed by the lattice shape, each chunk
is computed by the same operations whatever thread runs it, and reductions run in chunk order.

    use_threads(T)      numba.set_num_threads(min(T, numba's pool size)) for this thread
    run_chunks(T, fn, n)  fn(c) for c = 0 .. n-1 on T threads (thread t: a contiguous block of c);
                          fn must release the GIL for most of its time (FFTW execute, nogil numba)
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numba

log = logging.getLogger(__name__)
_pools: dict[int, ThreadPoolExecutor] = {}
_lock = threading.Lock()
_warned: set[int] = set()


def numba_threads(threads: int) -> int:
    """The numba thread count used for `threads`: numba's pool holds NUMBA_NUM_THREADS (default: the
    machine's cores) and cannot grow, so larger requests are capped (results do not depend on it)."""
    cap = int(numba.config.NUMBA_NUM_THREADS)
    t = max(1, min(int(threads), cap))
    if t < threads and threads not in _warned:
        _warned.add(threads)
        log.warning("threads=%d but numba's pool has %d threads (NUMBA_NUM_THREADS): sparse steps use %d",
                    threads, cap, t)
    return t


def start_pool() -> None:
    """Start numba's thread pool now (numba.get_num_threads starts it). A loop loaded from numba's disk
    cache that takes records (records.py) and links the parallel sparse loops crashed (segmentation
    fault) when it ran first in a process whose pool was not started: Propagator() calls this, so that
    every sparse loop runs after it (tests/test_records.py)."""
    numba.get_num_threads()


def use_threads(threads: int) -> None:
    """Set numba's thread count for parallel loops started from the calling thread."""
    t = numba_threads(threads)
    if numba.get_num_threads() != t:
        numba.set_num_threads(t)


def _pool(threads: int) -> ThreadPoolExecutor:
    with _lock:
        p = _pools.get(threads)
        if p is None:
            p = _pools[threads] = ThreadPoolExecutor(threads - 1, thread_name_prefix="hpcepm-fft")
        return p


def _block(fn: Callable[[int], None], lo: int, hi: int) -> None:
    for c in range(lo, hi):
        fn(c)


def run_chunks(threads: int, fn: Callable[[int], None], n: int) -> None:
    """fn(0) .. fn(n - 1), thread t of `threads` taking c in [t n / T, (t + 1) n / T); the caller is
    thread 0. Returns when all are done; re-raises the first exception."""
    T = max(1, min(int(threads), n))
    if T == 1:
        _block(fn, 0, n)
        return
    pool = _pool(T)
    futs = [pool.submit(_block, fn, t * n // T, (t + 1) * n // T) for t in range(1, T)]
    try:
        _block(fn, 0, n // T)
    finally:
        for f in futs:
            f.result()
