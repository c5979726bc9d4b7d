"""Thread count of the BLAS behind the fit's matrix products.

The fit's products are small (an image times a few dozen columns). On a machine whose
cores are busy, a multi-threaded BLAS makes them several times slower, its threads waiting
for cores (seen here: 207 ms instead of 71 ms for a 2048 x 2048 image at a load of 5), for
a gain of at most the core count when the machine is idle. One thread by default.
"""

from __future__ import annotations

import contextlib
import functools

from threadpoolctl import ThreadpoolController

__all__ = ["BLAS_THREADS", "limited_blas"]

#: BLAS threads during :func:`phasepose.measure` (None: leave the library's own setting).
BLAS_THREADS: int | None = 1

_controller: ThreadpoolController | None = None


def _limit():
    global _controller
    if BLAS_THREADS is None:
        return contextlib.nullcontext()
    if _controller is None:  # finds the loaded BLAS libraries once (about 1 ms)
        _controller = ThreadpoolController()
    return _controller.limit(limits=BLAS_THREADS, user_api="blas")


def limited_blas(fun):
    """Decorator: run ``fun`` with at most ``BLAS_THREADS`` BLAS threads."""

    @functools.wraps(fun)
    def wrapper(*args, **kwargs):
        with _limit():
            return fun(*args, **kwargs)

    return wrapper
