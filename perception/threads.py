"""One thread per numerical kernel while a CPU backend runs its own workers.

NumPy, SciPy and OpenCV each bundle an OpenBLAS, and OpenCV and torch keep thread pools of their own.
Each pool sizes itself to the machine and spin-waits between calls, so on a loaded 2-core machine a
vector norm inside scipy's least squares cost 8 ms of CPU instead of 0.05 ms, and the classical
backends burnt about a third of their CPU time waiting (issue 20: 70 -> 44 s CPU on a 40-frame survey
with one thread per kernel, same results).  The backends parallelise explicitly (two worker threads
in the reconstruction), so inside them every kernel runs on one thread.

:func:`single_kernel_threads` sets the pools to ``n`` threads and restores them on exit: the BLAS
libraries through threadpoolctl (it finds every OpenBLAS/MKL/BLIS the process has loaded), OpenCV's
and torch's pools through their own setters.  The environment variable ``DROPZONE_KERNEL_THREADS``
overrides ``n``; ``0`` leaves the pools as they are (the previous behaviour;
``benchmarks/bench_speed.py`` runs it as its baseline).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager

from threadpoolctl import threadpool_info, threadpool_limits

from perception.errors import InputError

__all__ = ["single_kernel_threads", "kernel_thread_counts", "ENV"]

ENV = "DROPZONE_KERNEL_THREADS"


def kernel_thread_counts() -> dict[str, list[int]]:
    """Threads each loaded pool uses now: ``{"openblas": [...], "opencv": [n], "torch": [n]}``."""
    out: dict[str, list[int]] = {
        "openblas": [int(i["num_threads"]) for i in threadpool_info() if i.get("internal_api") == "openblas"]}
    cv2 = sys.modules.get("cv2")
    if cv2 is not None:
        out["opencv"] = [int(cv2.getNumThreads())]
    torch = sys.modules.get("torch")
    if torch is not None:
        out["torch"] = [int(torch.get_num_threads())]
    return out


def _threads_wanted(n: int) -> int:
    env = os.environ.get(ENV, "").strip()
    if not env:
        return n
    try:
        return int(env)
    except ValueError:
        raise InputError(f"{ENV}={env!r} is not a whole number of threads") from None


@contextmanager
def _pool(get: Callable[[], int], put: Callable[[int], None], n: int) -> Iterator[None]:
    before = get()
    put(n)
    try:
        yield
    finally:
        put(before)


@contextmanager
def single_kernel_threads(n: int = 1) -> Iterator[None]:
    """Run the body with every loaded BLAS, OpenCV and (if imported) torch at ``n`` threads
    (``DROPZONE_KERNEL_THREADS`` when set; ``0``: as they are)."""
    n = _threads_wanted(n)
    if n <= 0:
        yield
        return
    with ExitStack() as stack:
        stack.enter_context(threadpool_limits(limits=n, user_api="blas"))
        cv2 = sys.modules.get("cv2")
        if cv2 is not None:
            stack.enter_context(_pool(cv2.getNumThreads, cv2.setNumThreads, n))
        torch = sys.modules.get("torch")
        if torch is not None:
            stack.enter_context(_pool(torch.get_num_threads, torch.set_num_threads, n))
        yield
