"""Temporarily limit the BLAS thread pools of this process (``threadpoolctl``).

The filters of this stage work on matrices of at most 14 x 14: BLAS threads bring no
speed, but after a LAPACK call (``np.linalg.inv`` in filterpy) idle OpenBLAS workers
busy-wait and take the CPU from the filter loops (docs/decisions/estimation-blas-threads.md).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from threadpoolctl import threadpool_limits


@contextmanager
def limit_blas_threads(n: int | None = 1) -> Iterator[None]:
    """Within the block, BLAS libraries use at most ``n`` threads (None: unchanged)."""
    if n is None:
        yield
        return
    with threadpool_limits(limits=int(n), user_api="blas"):
        yield
