"""Give the C heap's free pages back to the OS in a long-lived process (glibc only; a no-op elsewhere).

glibc keeps freed chunks in its heaps and returns only the top of a heap on its own; ``malloc_trim(0)``
also ``madvise``s every whole free page inside the heaps, so the resident set drops while the heap's
layout (and every computed value) stays the same. On the 30-minute corridor run the pipeline holds
3-8 MiB free in the heap (``mallinfo2().fordblks``); a trim every 100 keyframes returns ~2.8 MiB each
time for ~0.7 ms (docs/performance.md "Reduced graph: odometry chain, allocator").

:func:`trim` calls it once; :class:`Trimmer` calls it every ``every`` ticks (e.g. keyframes) and keeps
the count and the CPU seconds spent (of the calling thread). Where the C library has no
``malloc_trim`` (musl, macOS, Windows) both do nothing and report it. glibc holds each arena's lock
while it trims (up to ~9 ms measured): other threads' mallocs wait that long.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import time
from functools import lru_cache


@lru_cache(maxsize=1)
def _malloc_trim():
    """glibc's ``int malloc_trim(size_t pad)``, or None where the C library does not have it."""
    for name in ("libc.so.6", ctypes.util.find_library("c")):
        if not name:
            continue
        try:
            fn = ctypes.CDLL(name).malloc_trim
        except (OSError, AttributeError):
            continue
        fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
        return fn
    return None


def available() -> bool:
    """Whether the C library has ``malloc_trim`` (glibc)."""
    return _malloc_trim() is not None


def trim() -> bool:
    """``malloc_trim(0)``: return the heaps' free whole pages to the OS. True when memory was
    released; False when none was or the C library has no ``malloc_trim``. Thread-safe (glibc locks
    each arena); values computed before and after are unaffected."""
    fn = _malloc_trim()
    return bool(fn(0)) if fn is not None else False


class Trimmer:
    """:func:`trim` every ``every`` calls of :meth:`tick` (0 = never). ``calls`` counts the trims made,
    ``cpu_s`` their CPU time (s, the calling thread's)."""

    def __init__(self, every: int):
        if not isinstance(every, int) or every < 0:
            raise ValueError(f"every must be an integer >= 0, got {every!r}")
        self.every = every if available() else 0
        self.calls = 0
        self.cpu_s = 0.0
        self._ticks = 0

    def tick(self) -> bool:
        """Count one tick; trim when ``every`` have passed since the last trim. True when it trimmed."""
        if self.every == 0:
            return False
        self._ticks += 1
        if self._ticks < self.every:
            return False
        self._ticks = 0
        start = time.thread_time()
        trim()
        self.cpu_s += time.thread_time() - start
        self.calls += 1
        return True
