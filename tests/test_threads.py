"""perception.threads: kernels run on one thread inside the context, and get their pools back after."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from perception.errors import InputError
from perception.threads import kernel_thread_counts, single_kernel_threads


def test_single_kernel_threads_sets_and_restores_every_pool() -> None:
    np.linalg.norm(np.ones(10))  # numpy's OpenBLAS is loaded
    cv2.setNumThreads(2)
    before = kernel_thread_counts()
    if not before["openblas"]:
        pytest.skip("no OpenBLAS loaded in this process (another BLAS build)")
    with single_kernel_threads():
        inside = kernel_thread_counts()
        assert inside["opencv"] == [1]
        assert inside["openblas"] == [1] * len(before["openblas"])
    assert kernel_thread_counts() == before


def test_single_kernel_threads_restores_after_an_error() -> None:
    cv2.setNumThreads(2)
    before = kernel_thread_counts()
    with pytest.raises(ZeroDivisionError), single_kernel_threads():
        _ = 1 / 0
    assert kernel_thread_counts() == before


def test_environment_zero_leaves_the_pools_alone(monkeypatch: pytest.MonkeyPatch) -> None:
    cv2.setNumThreads(2)
    monkeypatch.setenv("DROPZONE_KERNEL_THREADS", "0")
    with single_kernel_threads():
        assert kernel_thread_counts()["opencv"] == [2]
    monkeypatch.setenv("DROPZONE_KERNEL_THREADS", "two")
    with pytest.raises(InputError, match="DROPZONE_KERNEL_THREADS"), single_kernel_threads():
        pass
