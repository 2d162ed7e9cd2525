"""backend/wheel_history.py: the wheel odometry with most of its messages spilled to the scratch file
answers every query bit for bit as with all of them in RAM; the RAM part stays bounded."""

import numpy as np
import pytest

from mmwave_slam.backend.config import KinematicsConfig
from mmwave_slam.backend.kinematics import WheelOdometry
from mmwave_slam.backend.wheel_history import WheelHistory
from mmwave_slam.io.events import WheelSpeeds


def _pair(hold: str, keep: int, n: int = 2000, seed: int = 3):
    rng = np.random.default_rng(seed)
    t = 5.0 + np.cumsum(rng.uniform(0.005, 0.04, n))
    w = rng.normal(2.0, 1.5, (n, 2))
    odos = []
    for k in (keep, 10 * n):
        odo = WheelOdometry(0.05, 0.3, KinematicsConfig(hold=hold, history_in_memory=k))
        for ti, (wl, wr) in zip(t, w):
            assert odo.add(WheelSpeeds(float(ti), float(wl), float(wr)))
        odos.append(odo)
    return t, odos, rng


@pytest.mark.parametrize("hold", ["zoh", "mean"])
def test_spilled_history_answers_bit_for_bit(hold):
    t, (small, full), rng = _pair(hold, keep=37)
    assert small.history.base >= 2000 - 2 * 37 and len(small.history.t) < 2 * 37    # nearly all on disk
    assert small.history.spilled.nbytes == 0             # the table keeps no RAM copy of the lists' rows
    assert full.history.base == 0 and len(small) == len(full) == 2000
    assert small.t_start == full.t_start and small.t_end == full.t_end
    queries = np.concatenate([rng.uniform(t[0], t[-1] + 0.05, 300), t[::97], [t[0], t[-1], t[36], t[37], t[74]]])
    for q in queries:                                    # random order: chunks re-read as needed
        np.testing.assert_array_equal(small.pose(float(q)), full.pose(float(q)))
    for a, b in rng.uniform(t[0], t[-1], (60, 2)):
        a, b = sorted((float(a), float(b)))
        for x, y in zip(small.increment_with_covariance(a, b), full.increment_with_covariance(a, b)):
            np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError):
        small.pose(t[0] - 1e-3)
    small.history.close()


def test_history_index_and_rows():
    h = WheelHistory(keep=3)
    for k in range(10):
        h.append(float(k), (k + 0.5, -k), (k, 2.0 * k, -1.0))
    assert len(h) == 10 and h.base == 6 and h.spilled_bytes == 6 * 48
    assert [h.bisect(x) for x in (-1.0, 0.0, 2.5, 3.0, 5.9, 6.0, 9.0, 99.0)] == [0, 1, 3, 4, 6, 7, 10, 10]
    assert h.times(1, 8) == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]
    assert h.rates(4) == (4.5, -4.0) and h.pose(2) == (2.0, 4.0, -1.0) and h.time(0) == 0.0 == h.first_t
    with pytest.raises(ValueError):
        WheelHistory(keep=0)


def test_history_chunks_are_spill_rows_chunks():
    h = WheelHistory(keep=4)
    rows = [(0.5 * k, (k + 0.25, -2.0 * k), (k / 3, 1e-9 * k, -k / 7)) for k in range(23)]
    for t, w, p in rows:
        h.append(t, w, p)
    assert h.base == 16 == len(h.spilled) and h.spilled_bytes == 16 * 48 and len(h.t) == 7
    np.testing.assert_array_equal(h.spilled.array(), [[t, *w, *p] for t, w, p in rows[:16]])
    for k in (15, 2, 9, 0, 22, 16):                      # any order: chunks re-read
        assert h.time(k) == rows[k][0] and h.rates(k) == rows[k][1] and h.pose(k) == rows[k][2]
    h.close()
    with pytest.raises(OSError, match="closed"):
        h.pose(3)
    assert h.pose(20) == rows[20][2]                     # the newest are still in RAM


def test_recent_messages_cost_six_doubles_each():
    """The messages kept in RAM are flat float64 buffers (48 bytes a message, plus the buffers'
    over-allocation), not Python floats and tuples (~270 bytes a message, freed in scattered blocks
    at every spill: the heap fragmentation of a long run). Measured with tracemalloc."""
    import tracemalloc

    n = 20000
    tracemalloc.start()
    try:
        h = WheelHistory(keep=4 * n)                     # nothing spills: all n held in RAM
        before = tracemalloc.get_traced_memory()[0]
        for k in range(n):                               # fresh objects, as WheelOdometry.add makes them
            h.append(0.02 * k, (1.0 + k * 1e-4, 2.0 - k * 1e-4), (k * 1e-3, -k * 1e-3, k * 1e-5))
        held = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    k = n - 1
    assert len(h) == n and h.pose(k) == (k * 1e-3, -k * 1e-3, k * 1e-5) and h.rates(7) == (1.0 + 7e-4, 2.0 - 7e-4)
    assert held / n < 64, f"{held / n:.0f} bytes per message held"
