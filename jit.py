"""Compiled kernels: the one place the package configures numba.

The per-frame work of the pipeline is many small array operations (tens of radar points per merged
frame), where numpy's per-call overhead, not arithmetic, sets the cost. Such a loop is written once, in
plain Python over arrays, and decorated with :func:`kernel`; numba compiles it on first use and keeps
the machine code in ``__pycache__`` (``cache=True``), so later processes load it in milliseconds.
Kernels release the GIL (``nogil=True``): the keyframe worker thread runs beside the frame path.
``MMWAVE_SLAM_NO_JIT=1`` runs every kernel as plain Python (debugging, coverage); results are the
same, only slower.
"""

from __future__ import annotations

import os
from typing import Callable, TypeVar

F = TypeVar("F", bound=Callable)

DISABLED = os.environ.get("MMWAVE_SLAM_NO_JIT", "") not in ("", "0")


def kernel(fn: F) -> F:
    """Compile ``fn`` with numba (nopython, cached, no GIL); identity when JIT is disabled."""
    if DISABLED:
        return fn
    import numba

    return numba.njit(cache=True, nogil=True, fastmath=False)(fn)
