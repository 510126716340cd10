"""BLAS on one thread: the project's linear algebra is on small matrices.

The refinement and the rule work on stacks of 3×3 and 4×4 matrices (`scipy.linalg.expm`, `lstsq`), where a
second OpenBLAS thread only costs its hand-over. On a loaded machine it costs much more: with the other core
of a 2-core machine busy, the E3 tuner's decision took 8-15 ms p50 against 6.6 ms on one thread, and the
extended gray-box 103-107 ms against 48 ms (2026-12-24; profiled beside a benchmark of the tuner that had
two BLAS threads too: 115 ms against 17 ms). Every process the project starts (the nodes, the command line)
calls `one_blas_thread` before its work. Only BLAS is limited: PyTorch's own threads (`train --threads`)
are not BLAS's.
"""
from __future__ import annotations

__all__ = ["one_blas_thread"]


def one_blas_thread() -> None:
    """Limit the BLAS libraries loaded in this process (and any loaded later by the same ones) to one thread."""
    import numpy  # noqa: F401  (loads OpenBLAS, so that the limit reaches it)
    from threadpoolctl import threadpool_limits
    threadpool_limits(1, user_api="blas")
