"""Threads of the fit: the BLAS behind its matrix products, and the passes over the pixels.

The fit's products are small (an image times a few dozen columns). On a machine whose
cores are busy, a multi-threaded BLAS makes them several times slower, its threads waiting
for cores, for a gain of at most the core count when the machine is idle. So the BLAS gets
one thread, and the passes over the pixels are shared out instead by rows, in blocks,
between ``PASS_THREADS`` threads of our own: numpy releases the GIL in its products and
element-wise operations, and a thread that finds no free core simply waits its turn.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import os
import threading

from threadpoolctl import ThreadpoolController

__all__ = ["BLAS_THREADS", "PASS_THREADS", "limited_blas", "run_aside", "set_pass_threads", "split_rows"]

#: BLAS threads during :func:`phasepose.measure` (None: leave the library's own setting).
BLAS_THREADS: int | None = 1

#: Threads that share a pass over the pixels (1: the calling thread alone). Worker
#: processes of batch jobs set 1: their parallelism is the processes.
PASS_THREADS: int = min(4, os.cpu_count() or 1)


def set_pass_threads(n: int) -> None:
    """Set :data:`PASS_THREADS`, the threads that share a pass over the pixels.

    Parameters
    ----------
    n : int
        At least 1 (1: the calling thread alone, as in the worker processes of a batch job).
    """
    global PASS_THREADS
    if int(n) < 1:
        raise ValueError(f"the number of pass threads must be at least 1 (got {n})")
    PASS_THREADS = int(n)


# Fewer pixels than this per thread are not worth a hand-over: below it, handing a part to
# another thread costs more than sharing the work saves (a central crop stays in one thread).
_MIN_PIXELS_PER_THREAD = 256 * 1024

_controller: ThreadpoolController | None = None
_pool: concurrent.futures.ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def _limit():
    """The context that limits the BLAS threads to ``BLAS_THREADS``."""
    global _controller
    if BLAS_THREADS is None:
        return contextlib.nullcontext()
    if _controller is None:  # made once: it inspects every loaded library
        _controller = ThreadpoolController()
    return _controller.limit(limits=BLAS_THREADS, user_api="blas")


_limited = threading.local()  # whether this thread is inside a limited_blas call already


def limited_blas(fun):
    """Decorator: run ``fun`` with at most ``BLAS_THREADS`` BLAS threads.

    Nested calls keep the outer limit (setting it again would call into every BLAS library
    each time).

    Parameters
    ----------
    fun : callable
        The function to wrap.

    Returns
    -------
    callable
        ``fun`` under the limit (``BLAS_THREADS`` None: unchanged behaviour).
    """

    @functools.wraps(fun)
    def wrapper(*args, **kwargs):
        if getattr(_limited, "active", False):
            return fun(*args, **kwargs)
        _limited.active = True
        try:
            with _limit():
                return fun(*args, **kwargs)
        finally:
            _limited.active = False

    return wrapper


def _forget_pool() -> None:
    # a forked child has none of the parent's threads: it must start its own pool
    global _pool, _pool_lock
    _pool = None
    _pool_lock = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def _executor() -> concurrent.futures.ThreadPoolExecutor:
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = concurrent.futures.ThreadPoolExecutor(max_workers=max(1, os.cpu_count() or 1),
                                                          thread_name_prefix="phasepose-pass")
        return _pool


def run_aside(fun, *args, **kwargs) -> concurrent.futures.Future:
    """Start ``fun(*args, **kwargs)`` in a pass thread, to overlap work of the calling thread.

    With ``PASS_THREADS`` 1 (the worker processes of batch jobs) it runs here, at once. The
    caller must not change what ``fun`` reads until it has its result.

    Parameters
    ----------
    fun : callable
        The work: it must not wait for the calling thread.
    *args, **kwargs
        Its arguments.

    Returns
    -------
    concurrent.futures.Future
        Its result (or exception).
    """
    if int(PASS_THREADS) <= 1:
        done: concurrent.futures.Future = concurrent.futures.Future()
        try:
            done.set_result(fun(*args, **kwargs))
        except Exception as err:  # noqa: BLE001 - handed to the caller with the future, as the pool would
            done.set_exception(err)
        return done
    return _executor().submit(fun, *args, **kwargs)


def split_rows(work, n_rows: int, row_size: int, align: int = 1) -> None:
    """Run ``work(r0, r1)`` over ``[0, n_rows)`` in up to ``PASS_THREADS`` contiguous parts.

    The first part runs in the calling thread; parts are fewer where each would hold fewer
    than ``_MIN_PIXELS_PER_THREAD`` pixels. ``work`` must write disjoint rows of its outputs
    only.

    Parameters
    ----------
    work : callable
        ``work(r0, r1)`` processes rows ``r0 .. r1 - 1``.
    n_rows : int
        Rows in all.
    row_size : int
        Pixels per row.
    align : int
        Parts start at multiples of this (a caller's block size, rows).

    Raises
    ------
    Exception
        Whatever a part raised, re-raised here after all parts have ended.
    """
    n = max(1, min(int(PASS_THREADS), n_rows * row_size // _MIN_PIXELS_PER_THREAD))
    if n == 1:
        work(0, n_rows)
        return
    step = -(-n_rows // n)
    step = -(-step // align) * align
    bounds = [(r0, min(n_rows, r0 + step)) for r0 in range(0, n_rows, step)]
    pool = _executor()
    futures = [pool.submit(work, r0, r1) for r0, r1 in bounds[1:]]
    try:
        work(*bounds[0])
    finally:
        for f in futures:
            f.exception()  # wait for every part before anything is raised
    for f in futures:
        f.result()
