"""One BLAS thread for the detector's numerics.

The detector's products are small (20 x 20 factors, chunks of 32k rows) and
EM is hundreds of tiny LAPACK calls. On the 2-core gateway, multithreaded
OpenBLAS made them 3-10x slower (measured: distances of a 1-h recording
0.08 s with one thread vs 0.24 s with two; a calibration fit 0.2 s vs 2.9 s),
so every entry point runs inside :func:`one_blas_thread`.
"""

from __future__ import annotations

from contextlib import AbstractContextManager

from threadpoolctl import ThreadpoolController

__all__ = ["one_blas_thread"]

_controller: ThreadpoolController | None = None


def one_blas_thread() -> AbstractContextManager:
    """Context limiting BLAS to one thread (cheap: ~10 us once set up)."""
    global _controller
    if _controller is None:  # created lazily, once numpy/scipy are loaded
        _controller = ThreadpoolController()
    return _controller.limit(limits=1, user_api="blas")
