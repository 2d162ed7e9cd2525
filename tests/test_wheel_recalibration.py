"""Wheel factors from before the wheel translation scale settled are re-added with it."""

from __future__ import annotations

import numpy as np

from mmwave_slam.backend.calibration import scale_increment
from mmwave_slam.backend.candidates import Candidate, span_scale
from mmwave_slam.backend.config import BackendConfig
from mmwave_slam.backend.graph_backend import KeyframeInput, OnlineBackend
from mmwave_slam.backend.keyframes import Keyframe
from mmwave_slam.backend import wheel_recalibration as wr

STEP = np.array([0.2, 0.0, 0.0])          # m, m, rad: a straight drive, one keyframe every 0.2 m
COV = np.diag([1e-4, 1e-4, 1e-4])


def _drive(backend: OnlineBackend, scales: list) -> np.ndarray:
    """Keyframes 0..len(scales) on wheel factors alone; keyframe k+1's increment is STEP at scale k."""
    backend.add(KeyframeInput(Keyframe(0, 0.0, np.zeros(3), None, 0.0)), search_loops=False)
    for k, scale in enumerate(scales, start=1):
        kt = 1.0 if scale is None else scale[0]
        delta = STEP * np.array([kt, kt, 1.0])
        kf = Keyframe(k, float(k), np.array([0.2 * k, 0.0, 0.0]), None, 0.2 * k)
        backend.add(KeyframeInput(kf, delta, COV, None, scale), search_loops=False)
    return backend.graph.poses()


def _wheel_x(backend: OnlineBackend) -> dict[tuple, float]:
    return {r.keys: float(r.measured[0]) for r in backend.graph.factors("wheel")}


def test_factors_before_the_scale_was_known_are_re_added_with_it():
    backend = OnlineBackend()
    settled = (1.01, 1e-6)                               # 1-sigma 0.1 %: settled at once
    poses = _drive(backend, [(1.0, 0.0)] * 10 + [settled] * 5)
    x = _wheel_x(backend)
    assert len(x) == 15 and all(abs(v - 0.202) < 1e-9 for v in x.values())
    assert np.isclose(poses[-1, 0], 15 * 0.202, atol=1e-6)   # the first stretch is 1 % longer too
    rep = backend.recalibration.report()
    assert rep["recalibrated_wheel_factors"] == 10 and rep["recalibration_updates"] == 1
    assert rep["settled_scale"] == 1.01 and not backend.recalibration.remembered   # memory freed


def test_the_scale_is_followed_until_it_settles():
    backend = OnlineBackend()
    early, close, later, settled = (1.004, 9e-6), (1.0045, 8e-6), (1.007, 4e-6), (1.008, 1e-6)
    _drive(backend, [(1.0, 0.0)] * 4 + [early] * 3 + [close] * 3 + [later] * 3 + [settled] * 2)
    x = _wheel_x(backend)
    assert all(abs(v - 0.2016) < 1e-9 for v in x.values())   # every factor ends at the settled 1.008
    rec = backend.recalibration
    # keyframe 5: 1.0 -> 1.004 (factors 1-4); keyframe 8: 1.004 -> 1.0045 is within STEP (none);
    # keyframe 11: 1.004 / 1.0045 -> 1.007 (1-10); keyframe 14: settled, every other one -> 1.008 (1-13)
    assert rec.updates == 3 and rec.recalibrated == 4 + 10 + 13
    assert rec.settled_scale == 1.008


def test_unknown_scales_and_a_scale_that_never_settles(monkeypatch):
    backend = OnlineBackend()
    _drive(backend, [None] * 5 + [(1.01, 1e-6)])          # not known (an older frontend cache): left alone
    assert backend.recalibration.recalibrated == 0
    monkeypatch.setattr(wr, "MAX_PENDING", 5)
    backend = OnlineBackend()
    _drive(backend, [(1.0, 0.0)] * 8)
    assert backend.recalibration.given_up and not backend.recalibration.remembered
    backend = OnlineBackend()
    _drive(backend, [(1.0, 0.0)] * 3)
    backend.recalibration.stop("handed over")                  # the reduced graph took over: nothing kept
    assert backend.recalibration.given_up == "handed over" and not backend.recalibration.remembered
    assert backend.recalibration.on_keyframe((1.01, 1e-6)) == 0
    off = OnlineBackend(BackendConfig.model_validate({"graph": {"recalibrate_wheel_factors": False}}))
    _drive(off, [(1.0, 0.0)] * 5 + [(1.01, 1e-6)])
    assert off.recalibration.recalibrated == 0
    assert sorted(round(v, 9) for v in _wheel_x(off).values()) == [0.2] * 5 + [0.202]


def test_span_scale_and_scale_increment():
    c = [Candidate(i, float(i), np.zeros(3), None, STEP, COV, None, s)
         for i, s in enumerate([None, (1.0, 0.0), (1.0, 0.0)])]
    assert span_scale(c) == (1.0, 0.0)
    assert span_scale([*c, Candidate(3, 3.0, np.zeros(3), None, STEP, COV, None, (1.01, 1e-6))]) is None
    d, cov = scale_increment(np.array([0.3, 0.4, 0.1]), COV, 1.01, 1e-6, 1.02, 4e-6)
    assert np.allclose(d, [0.303, 0.404, 0.102])
    assert np.isclose(cov[0, 0], 1e-4 * 1.01 ** 2 + 1e-6 * 0.09) and np.isclose(cov[2, 2], 1e-4 * 1.02 ** 2 + 4e-6 * 0.01)
