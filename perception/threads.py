"""One thread per numerical kernel while a CPU backend runs its own workers.

NumPy, SciPy and OpenCV each bundle an OpenBLAS, and OpenCV and torch keep thread pools of their own.
Each pool sizes itself to the machine and spin-waits between calls, so on a loaded 2-core machine a
vector norm inside scipy's least squares cost 8 ms of CPU instead of 0.05 ms, and the classical
backends burnt about a third of their CPU time waiting (issue 20: 70 -> 44 s CPU on a 40-frame survey
with one thread per kernel, same results).  The backends parallelise explicitly (two worker threads
in the reconstruction), so inside them every kernel runs on one thread.

:func:`single_kernel_threads` sets the loaded pools to ``n`` threads and restores them on exit.  An
OpenBLAS is found among the shared libraries the process has loaded (``/proc/self/maps``; elsewhere
only OpenCV and torch are set).  The environment variable ``DROPZONE_KERNEL_THREADS`` overrides
``n``; ``0`` leaves the pools as they are (the previous behaviour; ``benchmarks/bench_speed.py``
runs it as its baseline).
"""

from __future__ import annotations

import ctypes
import logging
import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path

from perception.errors import InputError

__all__ = ["single_kernel_threads", "kernel_thread_counts", "ENV"]

ENV = "DROPZONE_KERNEL_THREADS"

log = logging.getLogger("perception.threads")

_SYMBOLS = [(f"{pre}openblas_get_num_threads{suf}", f"{pre}openblas_set_num_threads{suf}")
            for pre in ("scipy_", "") for suf in ("64_", "")]


@lru_cache(maxsize=8)
def _openblas(path: str) -> tuple[Callable[[], int], Callable[[int], None]] | None:
    """(get, set) of the OpenBLAS at ``path`` (already loaded, so dlopen returns its handle), or None."""
    try:
        lib = ctypes.CDLL(path)
    except OSError:
        return None
    for get_name, set_name in _SYMBOLS:
        get, put = getattr(lib, get_name, None), getattr(lib, set_name, None)
        if get is not None and put is not None:
            get.restype, put.argtypes = ctypes.c_int, [ctypes.c_int]
            return get, put
    return None


def _loaded_openblas() -> list[tuple[Callable[[], int], Callable[[int], None]]]:
    try:
        maps = Path("/proc/self/maps").read_text().splitlines()
    except OSError:
        return []
    paths = sorted({line.split(maxsplit=5)[-1] for line in maps
                    if "openblas" in line.rsplit("/", 1)[-1].lower() and "/" in line})
    return [h for h in (_openblas(p) for p in paths) if h is not None]


def kernel_thread_counts() -> dict[str, list[int]]:
    """Threads each loaded pool uses now: ``{"openblas": [...], "opencv": [n], "torch": [n]}``."""
    out: dict[str, list[int]] = {"openblas": [get() for get, _ in _loaded_openblas()]}
    cv2 = sys.modules.get("cv2")
    if cv2 is not None:
        out["opencv"] = [int(cv2.getNumThreads())]
    torch = sys.modules.get("torch")
    if torch is not None:
        out["torch"] = [int(torch.get_num_threads())]
    return out


@contextmanager
def single_kernel_threads(n: int = 1) -> Iterator[None]:
    """Run the body with every loaded OpenBLAS, OpenCV and (if imported) torch at ``n`` threads
    (``DROPZONE_KERNEL_THREADS`` when set; ``0``: as they are)."""
    env = os.environ.get(ENV, "").strip()
    if env:
        try:
            n = int(env)
        except ValueError:
            raise InputError(f"{ENV}={env!r} is not a whole number of threads") from None
    if n <= 0:
        yield
        return
    blas = _loaded_openblas()
    before = [get() for get, _ in blas]
    cv2 = sys.modules.get("cv2")
    cv_before = cv2.getNumThreads() if cv2 is not None else None
    torch = sys.modules.get("torch")
    torch_before = torch.get_num_threads() if torch is not None else None
    try:
        for _, put in blas:
            put(n)
        if cv2 is not None:
            cv2.setNumThreads(n)
        if torch is not None:
            torch.set_num_threads(n)
        yield
    finally:
        for (_, put), k in zip(blas, before, strict=True):
            put(k)
        if cv2 is not None and cv_before is not None:
            cv2.setNumThreads(cv_before)
        if torch is not None and torch_before is not None:
            torch.set_num_threads(torch_before)
