"""Start numba's thread pool without changing torch's intra-op thread count.

numba's default threading layer on Linux is ``omp``: its pool runs on the GNU OpenMP runtime that
torch's CPU build also uses (one ``libgomp`` in the process). When the pool is started by the first
call of a ``parallel=True`` kernel, that call leaves the calling thread's OpenMP thread count at
numba's (``NUMBA_NUM_THREADS``, by default every core), and torch, whose intra-op count *is* that
OpenMP setting, then runs on that many threads: a ``torch.set_num_threads(1)`` or the
``OMP_NUM_THREADS=1`` that ``torchrun`` sets is silently undone at the first box_ops, pooling or
ray-casting kernel. Measured (torch 2.13 CPU, numba 0.68, 2 cores): ``torch.get_num_threads()`` 1
before the first kernel call, 2 after it. torch's reductions (BatchNorm's statistics among them)
round differently on 2 threads than on 1, so a run's floats depended on whether a numba kernel had
run before. Starting the pool through ``numba.get_num_threads()`` first does not touch that setting
(measured: 1 before, 1 after, and 1 after later kernel calls, in the starting thread and in others).

Every apro3d module that defines ``parallel=True`` kernels calls :func:`start_numba_threads` when
it is imported, before any of its kernels can run. numba's own thread count is not changed
(``numba.set_num_threads`` still decides it).
"""

from __future__ import annotations

import sys

__all__ = ["start_numba_threads"]

_started = False


def start_numba_threads() -> None:
    """Start numba's thread pool now (once per process), keeping torch's intra-op thread count.

    Safe to call any number of times. If starting the pool did change torch's count (another numba
    version, another threading layer), the count torch had before is set back.
    """
    global _started
    if _started:
        return
    import numba

    torch = sys.modules.get("torch")  # box_ops does not need torch: only restore where it is loaded
    before = torch.get_num_threads() if torch is not None else None
    numba.get_num_threads()  # starts the pool
    if torch is not None and torch.get_num_threads() != before:
        torch.set_num_threads(before)
    _started = True
