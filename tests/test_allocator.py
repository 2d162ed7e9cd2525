"""backend/allocator.py: malloc_trim(0) on glibc, a safe no-op where the C library lacks it."""

from __future__ import annotations

import numpy as np
import pytest

from mmwave_slam.backend import allocator
from mmwave_slam.backend.allocator import Trimmer


def test_trim_runs_and_keeps_data():
    data = [np.arange(1000.0) * k for k in range(200)]      # some heap traffic, then free half of it
    del data[::2]
    assert isinstance(allocator.trim(), bool)
    assert allocator.available() == (allocator._malloc_trim() is not None)
    np.testing.assert_array_equal(data[3], np.arange(1000.0) * 7)


def test_trimmer_cadence_and_bad_input():
    t = Trimmer(3)
    done = [t.tick() for _ in range(7)]
    if allocator.available():
        assert done == [False, False, True, False, False, True, False] and t.calls == 2 and t.cpu_s >= 0
    else:
        assert not any(done) and t.calls == 0
    never = Trimmer(0)
    assert not any(never.tick() for _ in range(5)) and never.calls == 0
    for bad in (-1, 2.5, None):
        with pytest.raises(ValueError, match="every"):
            Trimmer(bad)


def test_without_glibc_it_is_a_no_op(monkeypatch):
    """No malloc_trim in the C library (musl, macOS, Windows): trim() is False, a Trimmer never trims."""
    monkeypatch.setattr(allocator, "_malloc_trim", lambda: None)
    assert allocator.trim() is False and not allocator.available()
    t = Trimmer(1)
    assert t.every == 0 and not t.tick() and t.calls == 0


def test_lookup_survives_a_missing_library(monkeypatch):
    """ctypes finding no C library (OSError) or no symbol (AttributeError) gives None, not an error."""
    allocator._malloc_trim.cache_clear()

    class NoTrim:
        def __init__(self, name):
            if name == "libc.so.6":
                raise OSError("no such library")

    monkeypatch.setattr(allocator.ctypes, "CDLL", NoTrim)
    try:
        assert allocator._malloc_trim() is None and allocator.trim() is False
    finally:
        allocator._malloc_trim.cache_clear()
