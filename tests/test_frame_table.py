"""backend/candidates.py FrameTable: frame records read back bit for bit from RAM and from the scratch
file; stage times only on frames still in RAM (clear error otherwise); last_of stays exact."""

import numpy as np
import pytest

from mmwave_slam.backend.candidates import FrameRecord, FrameTable

STAGES = ("merge", "doppler", "upsample", "icp")


def _frames(n: int, seed: int = 0, per_candidate: int = 3) -> list[FrameRecord]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        odom = None if k % 11 == 5 else rng.normal(size=3) * 10
        out.append(FrameRecord(0.1 * k + rng.random() * 1e-3, odom, k // per_candidate,
                               {s: float(rng.random() * 5) for s in STAGES}))
    return out


def _same(a: FrameRecord, b: FrameRecord) -> None:
    assert a.t == b.t and a.candidate == b.candidate and type(b.candidate) is int
    assert (a.odom is None) == (b.odom is None)
    if a.odom is not None:
        np.testing.assert_array_equal(a.odom, b.odom)
    assert a.latency == b.latency


def test_spilled_frames_read_back_bit_for_bit():
    frames = _frames(200)
    tab = FrameTable(STAGES, chunk=16)
    assert [tab.append(f) for f in frames] == list(range(200))
    assert tab._rows.ram_base >= 200 - 32 and tab.nbytes() <= 3 * 16 * tab._rows.width * 8    # bounded RAM
    for a, b in zip(frames, tab):
        _same(a, b)
    for i in (0, 17, 150, 199, -1):
        _same(frames[i], tab[i])
    assert [f.candidate for f in tab[40:44]] == [13, 13, 14, 14]
    np.testing.assert_array_equal(tab.t, [f.t for f in frames])
    odom = np.array([f.odom if f.odom is not None else np.full(3, np.nan) for f in frames])
    np.testing.assert_array_equal(tab.odom, odom)
    np.testing.assert_array_equal(tab.latency_ms("icp"), [f.latency["icp"] for f in frames])
    np.testing.assert_array_equal(tab.latency_ms("graph"), np.zeros(200))
    copy = FrameTable.of(tab, STAGES)                     # all in RAM (a replay books to any frame)
    assert copy._rows.ram_base == 0 and len(copy) == 200
    _same(copy[3], frames[3])


def test_stage_times_only_on_frames_in_ram():
    tab = FrameTable(STAGES, chunk=8, max_stages=6)
    for f in _frames(50):
        tab.append(f)
    old, new = tab._rows.ram_base - 1, tab._rows.ram_base
    tab.add_ms(new, "graph", 2.5)                          # a new stage takes the next free column
    tab.add_ms(new, "graph", 0.5)
    tab.add_ms(-1, "loop", 1.0)
    assert tab[new].latency["graph"] == 3.0 and tab[-1].latency["loop"] == 1.0 and list(tab.stages)[4:] == ["graph", "loop"]
    assert tab.latency_ms("graph")[new] == 3.0 and tab.latency_ms("graph").sum() == 3.0
    with pytest.raises(ValueError, match="already on disk"):
        tab.add_ms(old, "graph", 1.0)
    with pytest.raises(ValueError, match="no free stage column"):
        tab.add_ms(new, "extra", 1.0)
    with pytest.raises(IndexError):
        tab.add_ms(50, "icp", 1.0)
    with pytest.raises(ValueError):
        FrameTable(("a", "a"))


def test_last_of_recent_old_and_missing_candidates():
    frames = _frames(100, per_candidate=4)
    tab = FrameTable(STAGES, chunk=8)
    for f in frames:
        tab.append(f)
    last = {}
    for i, f in enumerate(frames):
        last[f.candidate] = i
    for cand in (24, 23, 20, 3, 0):                        # newest (RAM) and old (scratch file)
        assert tab.last_of(cand) == last[cand]
    assert tab.last_of(25) is None and tab.last_of(-1) is None
    shuffled = FrameTable(STAGES, chunk=4)                 # not in candidate order: still exact
    for f in [frames[9], frames[0], *frames[10:30]]:
        shuffled.append(f)
    assert shuffled.last_of(0) == 1 and shuffled.last_of(2) == 3 and shuffled.last_of(7) == 21


def test_closed_table_says_so():
    tab = FrameTable(STAGES, chunk=4)
    for f in _frames(20):
        tab.append(f)
    tab.close()
    with pytest.raises(OSError, match="closed"):
        tab.t
