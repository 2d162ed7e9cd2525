"""SpillRows: rows read back bit for bit wherever they live; RAM bounded; clear errors."""

import numpy as np
import pytest

from mmwave_slam.backend.spill_rows import SpillRows


def _rows(n, width, seed=0):
    return np.random.default_rng(seed).normal(size=(n, width)) * 1e3


def test_rows_read_back_bit_for_bit_from_ram_and_file():
    data = _rows(1000, 5)
    t = SpillRows(5, chunk=64)
    for r in data[:500]:
        t.append(r)
    t.extend(data[500:])
    assert len(t) == 1000
    assert t.ram_base > 0 and t.spilled_bytes == t.ram_base * 5 * 8
    np.testing.assert_array_equal(t.array(), data)
    for i in (0, 63, 64, 500, t.ram_base - 1, t.ram_base, 999, -1):
        np.testing.assert_array_equal(t.row(i), data[i])
    np.testing.assert_array_equal(t.array(60, 200), data[60:200])
    np.testing.assert_array_equal(t.array(990), data[990:])
    np.testing.assert_array_equal(t.column(2), data[:, 2])
    assert t.array(10, 10).shape == (0, 5)


def test_ram_is_bounded_and_newest_chunk_stays_writable():
    t = SpillRows(3, chunk=16)
    for k in range(10_000):
        t.append((k, 2 * k, 3 * k))
        assert len(t) - t.ram_base >= min(len(t), 16)     # the newest chunk never spills
        assert t.nbytes <= 2 * 16 * 3 * 8 + 16 * 3 * 8
    t.recent()[-1, 1] = -1.0
    assert t.row(-1)[1] == -1.0 and t.row(9998)[1] == 2 * 9998
    assert t.row(5)[2] == 15.0


def test_errors():
    with pytest.raises(ValueError):
        SpillRows(0)
    t = SpillRows(2, chunk=4)
    with pytest.raises(IndexError):
        t.row(0)
    t.extend(np.ones((20, 2)))
    with pytest.raises(IndexError):
        t.row(20)
    with pytest.raises(IndexError):
        t.chunk_rows(5)
    with pytest.raises(ValueError):
        t.append((1.0, 2.0, 3.0))
    t.close()


def test_cut_or_closed_file_is_a_clear_error():
    t = SpillRows(2, chunk=4)
    t.extend(np.ones((20, 2)))
    t._file.truncate(40)
    with pytest.raises(OSError, match="cut"):
        t.row(5)
    t.close()
    with pytest.raises(OSError, match="closed"):
        t.row(0)
