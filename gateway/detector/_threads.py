"""One BLAS thread for the detector's numerics.

The detector's products are small (20 x 20 factors, chunks of 32k rows) and
EM is hundreds of tiny LAPACK calls. On the 2-core gateway, multithreaded
OpenBLAS made them 3-10x slower (measured: distances of a 1-h recording
0.08 s with one thread vs 0.24 s with two; a calibration fit 0.2 s vs 2.9 s),
so every entry point runs inside :func:`one_blas_thread`.

Two ways to get there:

- by default (library use: ``evaluate``, benchmarks, tests) each entry point
  limits BLAS to one thread for its own duration and restores the caller's
  setting afterwards;
- a process that is ours from start to end (the gateway runtime, its fit
  worker) calls :func:`limit_blas_threads_for_process` once at start; from
  then on :func:`one_blas_thread` does nothing. Entering and leaving the
  threadpoolctl limit queries every loaded BLAS library (~0.1 ms of CPU per
  call, 20+ calls a second live: a tenth of a live robot's CPU budget).
"""

from __future__ import annotations

import contextlib
from contextlib import AbstractContextManager

from threadpoolctl import ThreadpoolController

__all__ = ["limit_blas_threads_for_process", "one_blas_thread"]

_controller: ThreadpoolController | None = None
_process_limit: object | None = None  # the limiter set for good, kept so it is never undone


def limit_blas_threads_for_process() -> None:
    """Limit BLAS to one thread in this whole process, for good (idempotent).

    Only for a process that owns its thread settings (the gateway, its fit
    worker). numpy and scipy, which load the BLAS libraries the detector calls,
    are imported first, so the limit covers each of them. scikit-learn adds no
    BLAS of its own (only OpenMP, checked with ``threadpoolctl.threadpool_info``),
    so it need not be loaded here: the gateway's main process, which only
    scores, never loads it.
    """
    global _process_limit
    if _process_limit is not None:
        return
    import scipy.linalg  # noqa: F401  (loads scipy's OpenBLAS; numpy's is loaded already)

    _process_limit = ThreadpoolController().limit(limits=1, user_api="blas")


def one_blas_thread() -> AbstractContextManager:
    """Context limiting BLAS to one thread; nothing to do once the process is limited."""
    global _controller
    if _process_limit is not None:
        return contextlib.nullcontext()
    if _controller is None:  # created lazily, once numpy/scipy are loaded
        _controller = ThreadpoolController()
    return _controller.limit(limits=1, user_api="blas")
