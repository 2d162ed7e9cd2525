"""backend/record_log.py: candidates and keyframe updates read back from their compact rows equal the
objects they were, bit for bit; a candidate that still holds its scan stays an object."""

import dataclasses

import numpy as np
import pytest

from mmwave_slam.backend.candidates import Candidate
from mmwave_slam.backend.graph_backend import KeyframeUpdate
from mmwave_slam.backend.keyframes import Keyframe
from mmwave_slam.backend.record_log import CandidateLog, UpdateLog
from mmwave_slam.frontend.icp import IcpStep
from mmwave_slam.frontend.scan import MergedScan


def _step(rng, k: int) -> IcpStep:
    c = rng.normal(size=(3, 3))
    return IcpStep(k * 0.5, k * 0.5 + 0.5, bool(k % 3), "" if k % 3 else "few_points", rng.normal(size=3), c @ c.T,
                   rng.normal(size=3), rng.normal(size=3), c.T @ c, int(rng.integers(0, 900)),
                   int(rng.integers(0, 900)), float(rng.random()), float(rng.random() * 30))


def _candidates(n: int, rng) -> list[Candidate]:
    out = []
    for k in range(n):
        c = rng.normal(size=(3, 3))
        first = k == 0
        out.append(Candidate(k, 0.5 * k + rng.random() * 1e-3, rng.normal(size=3), None,
                             None if first else rng.normal(size=3), None if first else c @ c.T,
                             None if first or k % 7 == 0 else _step(rng, k)))
    return out


def _same(a, b) -> None:
    """Field by field equality of two dataclass objects (arrays bit for bit), recursing into dataclasses."""
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape
            np.testing.assert_array_equal(x, y)
        elif dataclasses.is_dataclass(x):
            _same(x, y)
        else:
            assert x == y and type(x) is type(y), (f.name, x, y)


def test_candidates_round_trip():
    rng = np.random.default_rng(1)
    cands = _candidates(300, rng)
    log = CandidateLog(keep=5, chunk=16)
    for c in cands:
        log.append(c)
    assert len(log) == 300 and log._n_rows == 295 and log.nbytes < 300 * 60 * 8
    assert log._rows.ram_base >= 295 - 2 * 16 and log._rows.spilled_bytes > 0     # most rows on disk
    assert log._reasons == ["", "few_points"]                                     # reasons as codes
    for a, b in zip(cands, log):
        _same(a, b)
    assert log[-1] is cands[-1] and log.recent(299) is cands[-1] and log.recent(3) is None
    assert log.held() == cands[-5:] and all(a is b for a, b in zip(log.held(), cands[-5:]))   # never rebuilt
    assert [c.index for c in log[10:13]] == [10, 11, 12]
    with pytest.raises(IndexError):
        log[300]


def test_a_candidate_with_its_scan_is_not_compacted():
    rng = np.random.default_rng(2)
    cands = _candidates(20, rng)
    scan = MergedScan(0.0, np.zeros((2, 3)), np.zeros((2, 3)), np.zeros(2, dtype=int), np.zeros(2), np.zeros(2))
    cands[0].scan = scan
    log = CandidateLog(keep=3)
    for c in cands:
        log.append(c)
    assert log._n_rows == 0 and log[0].scan is scan     # stuck behind the first: nothing lost
    cands[0].scan = None
    log.append(Candidate(20, 99.0, np.zeros(3), None))
    assert log._n_rows == 18 and log[5].scan is None


def test_updates_round_trip_with_shared_and_own_steps():
    rng = np.random.default_rng(3)
    cands = _candidates(80, rng)
    ulog = UpdateLog(lambda i: cands[i].icp, keep=4, chunk=5)   # delivered while its candidate is an object (as in the pipeline)
    ups = []
    for k in range(40):
        ci = 2 * k
        # a step composed over candidates, none (a span with a candidate without ICP), or the candidate's
        own = _step(rng, k) if k % 5 == 0 else None if k % 9 == 4 else cands[ci].icp
        kf = Keyframe(k, cands[ci].t, cands[ci].odom, None, 0.1 * k)
        kf.xy = None
        u = KeyframeUpdate(k, ci, cands[ci].t, rng.normal(size=3), kf, own, ["loop"] if k % 4 == 0 else [],
                           float(rng.random()), float(rng.random()), 3 * k, k + 1)
        ulog.append(u)
        ups.append(u)
    own = ulog._rows.array()[:, ulog._cols["own"]]
    assert ulog._n_rows == 36 and (own == 2).sum() == 8      # 8 of the compacted keyframes had their own step
    assert (own == 1).sum() == 4 and ulog._rows.ram_base >= 36 - 2 * 5              # 4 had none; rows on disk
    for a, b in zip(ups, ulog):
        _same(a, b)
    assert ulog[3].loops == [] and ulog[4].loops == ["loop"]


def test_closed_log_says_so():
    rng = np.random.default_rng(4)
    log = CandidateLog(keep=2, chunk=4)
    for c in _candidates(30, rng):
        log.append(c)
    log.close()
    with pytest.raises(OSError, match="closed"):
        log[0]
