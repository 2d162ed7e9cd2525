"""Wheel odometry: integrators against closed forms, convergence order, covariance vs Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest

from mmwave_slam.backend.config import KinematicsConfig, load_backend_config
from mmwave_slam.backend.kinematics import (
    METHODS, WheelOdometry, body_rates, compose_increments, increment_covariance, integrate,
    relative_pose, step_increments, step_jacobians, step_pose, tangent_covariance, wrap_angle)
from mmwave_slam.configs import ConfigError
from mmwave_slam.configs.robot import load_robot
from mmwave_slam.io.events import WheelSpeeds

R, B = 0.116, 0.64  # thesis robot wheel radius and wheel base (m)


def arc(v: float, w: float, t: float) -> np.ndarray:
    """Closed-form unicycle pose after time t from the origin (constant v, omega)."""
    if w == 0.0:
        return np.array([v * t, 0.0, 0.0])
    return np.array([v / w * np.sin(w * t), v / w * (1.0 - np.cos(w * t)), w * t])


def test_body_rates_from_wheels():
    v, w = body_rates(4.0, 6.0, R, B)
    assert v == pytest.approx(R * 5.0)
    assert w == pytest.approx(R * 2.0 / B)


@pytest.mark.parametrize("v, w", [(1.0, 0.0), (0.6, 0.4), (0.5, -1.3), (0.0, 0.8), (-0.3, 0.2)])
def test_exact_matches_closed_form(v, w):
    n, t = 37, 3.0
    poses = integrate(np.full(n, t / n), v, w, "exact")
    np.testing.assert_allclose(poses[-1], arc(v, w, t), atol=1e-9)
    # every intermediate pose too
    times = np.arange(n + 1) * t / n
    np.testing.assert_allclose(poses, np.array([arc(v, w, ti) for ti in times]), atol=1e-9)


@pytest.mark.parametrize("method", ["euler", "rk2"])
def test_straight_line_and_turn_in_place_are_exact_for_all(method):
    np.testing.assert_allclose(integrate(np.full(5, 0.2), 1.5, 0.0, method)[-1], [1.5, 0, 0], atol=1e-12)
    np.testing.assert_allclose(integrate(np.full(5, 0.2), 0.0, 0.7, method)[-1], [0, 0, 0.7], atol=1e-12)


@pytest.mark.parametrize("method, order", [("euler", 1), ("rk2", 2)])
def test_convergence_order_on_arc(method, order):
    v, w, t = 0.8, 0.9, 2.5
    errors = []
    for n in (20, 40, 80, 160):
        pose = integrate(np.full(n, t / n), v, w, method)[-1]
        errors.append(np.linalg.norm(pose[:2] - arc(v, w, t)[:2]))
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    np.testing.assert_allclose(ratios, 2.0**order, rtol=0.05)


def test_exact_is_smooth_through_zero_yaw_rate():
    omegas = np.array([-1e-3, -1e-6, -1e-12, 0.0, 1e-12, 1e-6, 1e-3])
    inc = step_increments(1.0, 1.0, omegas, "exact")
    # dy = v dt (1 - cos phi)/phi ~ phi/2: linear and continuous, no jump at 0
    np.testing.assert_allclose(inc[:, 1], omegas / 2.0, atol=1e-12)
    np.testing.assert_allclose(inc[:, 0], 1.0 - omegas**2 / 6.0, atol=1e-15)


@pytest.mark.parametrize("method", METHODS)
def test_step_jacobians_match_finite_differences(method):
    dt, v, eps = 0.05, 0.7, 1e-6
    for w in (0.0, 1e-4, 0.3, 25.0):  # phi across the series/closed-form switch at 1e-2
        jac = step_jacobians(dt, v, w, method)
        num_v = (step_increments(dt, v + eps, w, method) - step_increments(dt, v - eps, w, method)) / (2 * eps)
        num_w = (step_increments(dt, v, w + eps, method) - step_increments(dt, v, w - eps, method)) / (2 * eps)
        np.testing.assert_allclose(jac[:, 0], num_v, atol=1e-8)
        np.testing.assert_allclose(jac[:, 1], num_w, atol=1e-8)


def _monte_carlo(wl, wr, dt, cfg: KinematicsConfig, n_samples: int, rng: np.random.Generator):
    var = (cfg.wheel_rate_noise_density**2 + cfg.wheel_slip_variance * np.abs(np.stack([wl, wr]))) / dt
    noisy = np.stack([wl, wr])[:, None, :] + rng.standard_normal((2, n_samples, dt.size)) * np.sqrt(var)[:, None, :]
    v, w = body_rates(noisy[0], noisy[1], R, B)
    return integrate(np.broadcast_to(dt, v.shape), v, w, cfg.integrator)[:, -1, :]


@pytest.mark.parametrize("wl, wr", [(4.0, 4.0), (3.0, 5.5), (-2.0, 2.0)])  # straight, arc, turn in place
def test_covariance_matches_monte_carlo(wl, wr):
    cfg = KinematicsConfig()
    n = 100
    dt = np.full(n, 0.02)  # 2 s at the 50 Hz encoder rate
    wl_arr, wr_arr = np.full(n, wl), np.full(n, wr)
    mean, cov = increment_covariance(dt, wl_arr, wr_arr, R, B, cfg.wheel_rate_noise_density,
                                     cfg.wheel_slip_variance, cfg.integrator)
    samples = _monte_carlo(wl_arr, wr_arr, dt, cfg, 20000, np.random.default_rng(7))
    mc = np.cov(samples.T)
    # compare in the basis that whitens the prediction: tolerance ~10 % of each standard deviation
    white = np.linalg.cholesky(np.linalg.inv(cov + 1e-18 * np.eye(3)))
    np.testing.assert_allclose(white.T @ mc @ white, np.eye(3), atol=0.1)
    np.testing.assert_allclose(np.diag(mc), np.diag(cov), rtol=0.1)
    sigma = np.sqrt(np.diag(cov))
    assert np.all(np.abs(samples.mean(axis=0) - mean) < 4 * sigma / np.sqrt(20000) + 0.02 * sigma)


def test_covariance_grows_with_distance_and_turning():
    cfg = KinematicsConfig()
    dt = np.full(50, 0.02)
    def cov(wl, wr, steps):
        return increment_covariance(dt[:steps], np.full(steps, wl), np.full(steps, wr), R, B,
                                    cfg.wheel_rate_noise_density, cfg.wheel_slip_variance)[1]
    short, long = cov(4.0, 4.0, 25), cov(4.0, 4.0, 50)
    assert np.all(np.diag(long) > 1.8 * np.diag(short))
    assert cov(4.0, 4.0, 50)[1, 1] > 3.0 * cov(2.0, 2.0, 50)[1, 1]  # lateral ~ distance^2 * yaw variance
    assert cov(0.0, 0.0, 50)[0, 0] < 0.05 * long[0, 0]       # standing still: only the density


def _odometry(hold: str, rates) -> WheelOdometry:
    odo = WheelOdometry.from_robot(load_robot("thesis_3radar"), KinematicsConfig(hold=hold))
    for k, (wl, wr) in enumerate(rates):
        assert odo.add(WheelSpeeds(10.0 + 0.02 * k, wl, wr))
    return odo


def test_wheel_odometry_constant_rates_follow_the_arc():
    odo = _odometry("zoh", [(3.0, 5.0)] * 101)
    v, w = body_rates(3.0, 5.0, R, B)
    np.testing.assert_allclose(odo.pose(12.0), arc(float(v), float(w), 2.0), atol=1e-9)
    np.testing.assert_allclose(odo.pose(11.013), arc(float(v), float(w), 1.013), atol=1e-9)
    inc = odo.increment(10.5, 11.7)
    np.testing.assert_allclose(inc, arc(float(v), float(w), 1.2), atol=1e-9)
    inc2, cov = odo.increment_with_covariance(10.5, 11.7)
    np.testing.assert_allclose(inc2, inc, atol=1e-9)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    _, zero = odo.increment_with_covariance(11.0, 11.0)
    np.testing.assert_array_equal(zero, np.zeros((3, 3)))


def test_wheel_odometry_hold_rules_differ_as_documented():
    ramp = [(0.1 * k, 0.1 * k) for k in range(11)]  # wheels accelerate linearly
    dist = {hold: _odometry(hold, ramp).pose(10.2)[0] for hold in ("zoh", "mean")}
    # wheel angle = integral of a linear ramp: exact under the trapezoidal ("mean") rule
    assert dist["mean"] == pytest.approx(R * 0.5 * 1.0 * 0.2, rel=1e-12)
    assert dist["zoh"] == pytest.approx(R * 0.5 * 0.9 * 0.2, rel=1e-12)


def test_wheel_odometry_drops_and_counts_bad_messages_and_rejects_bad_queries():
    odo = _odometry("zoh", [(1.0, 1.0)] * 5)
    assert not odo.add(WheelSpeeds(10.01, 1.0, 1.0))
    assert not odo.add(WheelSpeeds(10.5, float("nan"), 1.0))
    assert odo.dropped == {"not_after_previous": 1, "non_finite": 1}
    assert len(odo) == 5
    with pytest.raises(ValueError, match="no wheel odometry"):
        odo.pose(9.0)
    with pytest.raises(ValueError, match="no wheel odometry"):
        odo.pose(10.08 + 0.5)
    with pytest.raises(ValueError, match="t1 >= t0"):
        odo.increment_with_covariance(10.05, 10.01)
    with pytest.raises(ValueError, match="no wheel-speed message"):
        WheelOdometry(R, B).pose(0.0)


def test_step_pose_is_bit_identical_to_the_array_path():
    rng = np.random.default_rng(11)
    dt = np.concatenate([rng.uniform(0, 0.05, 300), [0.0, 0.02, 0.02, 1e-9]])
    v = np.concatenate([rng.normal(0, 1.0, 300), [0.5, 0.0, -0.4, 1.0]])
    w = np.concatenate([rng.normal(0, 2.0, 300), [0.3, 0.0, 0.0, -0.0]])
    start = np.column_stack([rng.normal(0, 20, 304), rng.normal(0, 20, 304), rng.normal(0, 30, 304)])
    start[-1] = [0.0, 0.0, -0.0]
    for method in METHODS:
        for i in range(len(dt)):
            ref = compose_increments(step_increments(np.array([dt[i]]), v[i], w[i], method), start[i])[-1]
            got = np.array(step_pose(start[i], float(dt[i]), float(v[i]), float(w[i]), method))
            np.testing.assert_array_equal(got, ref, err_msg=f"{method} step {i}")
    with pytest.raises(ValueError, match="unknown integrator"):
        step_pose((0, 0, 0), 0.1, 1.0, 0.0, "midpoint")


class _ArrayOdometry:
    """The WheelOdometry arithmetic before the scalar fast path (numpy per step), as reference."""

    def __init__(self, cfg: KinematicsConfig):
        self.cfg, self.t, self.w, self.p = cfg, [], [], []

    def _rates(self, k, following):
        wl, wr = self.w[k]
        return ((wl + following[0]) / 2.0, (wr + following[1]) / 2.0) if (
            self.cfg.hold == "mean" and following is not None) else (wl, wr)

    def add(self, t, wl, wr):
        if self.t:
            v, om = body_rates(*self._rates(len(self.t) - 1, (wl, wr)), R, B)
            inc = step_increments(np.array([t - self.t[-1]]), v, om, self.cfg.integrator)[0]
            self.p.append(compose_increments(inc[None, :], self.p[-1])[-1])
        else:
            self.p.append(np.zeros(3))
        self.t.append(t)
        self.w.append((wl, wr))

    def pose(self, t):
        k = int(np.searchsorted(self.t, t, side="right")) - 1
        if t == self.t[k]:
            return self.p[k].copy()
        rates = np.array([self._rates(k, self.w[k + 1] if k + 1 < len(self.w) else None)])
        v, om = body_rates(rates[:, 0], rates[:, 1], R, B)
        inc = step_increments(np.diff(np.array([self.t[k], t])), v, om, self.cfg.integrator)
        return compose_increments(inc, self.p[k])[-1]


@pytest.mark.parametrize("hold", ["zoh", "mean"])
@pytest.mark.parametrize("method", METHODS)
def test_wheel_odometry_fast_path_is_bit_identical_on_random_sequences(method, hold):
    rng = np.random.default_rng(5 + METHODS.index(method))
    cfg = KinematicsConfig(integrator=method, hold=hold)
    odo, ref = WheelOdometry(R, B, cfg), _ArrayOdometry(cfg)
    t = 3.0 + np.cumsum(rng.uniform(0.005, 0.03, 400))           # 100 Hz-ish CAN with jitter
    rates = rng.normal(2.0, 3.0, (400, 2))
    rates[50:80] = rates[50:80, :1]                               # straight: omega exactly 0
    rates[120:140] = 0.0                                          # standing still
    for ti, (wl, wr) in zip(t, rates):
        assert odo.add(WheelSpeeds(float(ti), float(wl), float(wr)))
        ref.add(float(ti), float(wl), float(wr))
    queries = np.concatenate([rng.uniform(t[0], t[-1] + cfg.max_hold, 600), t[::7], [t[-1] + cfg.max_hold]])
    for q in queries:
        np.testing.assert_array_equal(odo.pose(float(q)), ref.pose(float(q)), err_msg=f"t={q}")
    a, b = np.sort(rng.uniform(t[0], t[-1], 2))
    np.testing.assert_array_equal(odo.increment(a, b), relative_pose(ref.pose(a), ref.pose(b)))
    assert np.abs(odo.pose(t[-1])).max() > 1.0                    # it went somewhere


def test_relative_pose_and_tangent_covariance():
    a, b = np.array([1.0, 2.0, np.pi / 2]), np.array([1.0, 3.0, np.pi])
    np.testing.assert_allclose(relative_pose(a, b), [1.0, 0.0, np.pi / 2], atol=1e-12)
    cov = np.diag([4.0, 1.0, 0.1])
    rotated = tangent_covariance([0.0, 0.0, np.pi / 2], cov)
    np.testing.assert_allclose(rotated, np.diag([1.0, 4.0, 0.1]), atol=1e-12)


def test_backend_config_loads_and_rejects_unknown_keys(tmp_path):
    cfg = load_backend_config()
    assert cfg.kinematics.integrator == "exact" and cfg.optimize.method == "lm"
    bad = tmp_path / "slam.yaml"
    bad.write_text("backend:\n  kinematics:\n    integrater: euler\n")
    with pytest.raises(ConfigError, match="integrater: unknown key"):
        load_backend_config(bad)
    bad.write_text("backend:\n  optimize:\n    method: newton\n")
    with pytest.raises(ConfigError, match="method"):
        load_backend_config(bad)


def _reference_covariance(dt, wl, wr, method):
    """The vectorized first-order propagation (step_jacobians, lever arms to the end pose)."""
    cfg = KinematicsConfig()
    v, w = body_rates(wl, wr, R, B)
    poses = integrate(dt, v, w, method)
    lever = np.repeat(np.eye(3)[None], len(dt), axis=0)
    lever[:, 0, 2] = -(poses[-1, 1] - poses[1:, 1])
    lever[:, 1, 2] = poses[-1, 0] - poses[1:, 0]
    rot = np.repeat(np.eye(3)[None], len(dt), axis=0)
    c, s = np.cos(poses[:-1, 2]), np.sin(poses[:-1, 2])
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1] = c, -s, s, c
    jac = lever @ rot @ step_jacobians(dt, v, w, method) @ np.array([[R / 2, R / 2], [-R / B, R / B]])
    with np.errstate(divide="ignore", invalid="ignore"):
        var = np.where(dt[:, None] > 0, (cfg.wheel_rate_noise_density ** 2 + cfg.wheel_slip_variance
                                         * np.abs(np.stack([wl, wr], axis=-1))) / dt[:, None], 0.0)
    return poses[-1], np.einsum("nij,nj,nkj->ik", jac, var, jac)


@pytest.mark.parametrize("method", METHODS)
def test_scalar_covariance_equals_the_jacobian_propagation(method):
    """increment_covariance (scalar loops) = the batched Jacobian form to rounding; the increment
    bit-identical to integrate (random segments, zero-length steps, near-zero and fast turns)."""
    cfg = KinematicsConfig()
    rng = np.random.default_rng(3)
    for trial in range(60):
        n = int(rng.integers(1, 30))
        dt = rng.uniform(0.0, 0.03, n)
        dt[rng.random(n) < 0.1] = 0.0
        wl = rng.normal(0.0, 5.0, n)
        wr = wl + rng.normal(0.0, (1e-4, 0.1, 3.0)[trial % 3], n)
        end, cov = increment_covariance(dt, wl, wr, R, B, cfg.wheel_rate_noise_density,
                                        cfg.wheel_slip_variance, method)
        ref_end, ref_cov = _reference_covariance(dt, wl, wr, method)
        np.testing.assert_array_equal(end[:2], ref_end[:2])
        assert end[2] == pytest.approx(float(wrap_angle(ref_end[2])), abs=0.0)
        np.testing.assert_allclose(cov, ref_cov, rtol=1e-12, atol=1e-15 * np.abs(ref_cov).max())


def _numpy_segments(odo, t0, t1):
    """The former numpy form of WheelOdometry's step split: knots t0, message times, t1; np.diff."""
    h = odo.history
    i0 = h.bisect(t0)
    i1 = max(h.bisect(t1), i0)
    inner = h.times(i0, i1)
    knots = np.array([t0, *inner, t1]) if t1 > t0 else np.array([t0])
    if t1 > t0 and i1 > i0 and inner[-1] == t1:
        knots = knots[:-1]
    w = np.array([odo._interval_rates(k, h.rates(k + 1) if k + 1 < len(h) else None)
                  for k in range(i0 - 1, i0 - 1 + len(knots) - 1)], dtype=np.float64).reshape(-1, 2)
    return np.diff(knots), w[:, 0], w[:, 1]


@pytest.mark.parametrize("hold", ["zoh", "mean"])
def test_increment_with_covariance_list_path_is_bit_identical(hold):
    """The list-based step split + scalar propagation equal increment_covariance on the numpy split,
    bit for bit, for windows inside, on and past message times (incl. the max_hold tail, t0 == t1)."""
    rng = np.random.default_rng(11)
    cfg = KinematicsConfig(hold=hold, history_in_memory=64)     # small: older messages spill to disk
    odo = WheelOdometry(R, B, cfg)
    t = 1.0 + np.cumsum(rng.uniform(0.005, 0.03, 300))
    for ti, (wl, wr) in zip(t, rng.normal(2.0, 3.0, (300, 2))):
        assert odo.add(WheelSpeeds(float(ti), float(wl), float(wr)))
    ends = np.concatenate([rng.uniform(t[0] + 0.1, t[-1] + cfg.max_hold, 200), t[10::11]])
    windows = [(float(e) - 0.1, float(e)) for e in ends] + [(float(t[3]), float(t[3])), (float(t[0]), float(t[-1]))]
    for t0, t1 in windows:
        inc, cov = odo.increment_with_covariance(t0, t1)
        ref_inc, ref_cov = increment_covariance(*_numpy_segments(odo, t0, t1), R, B, cfg.wheel_rate_noise_density,
                                                cfg.wheel_slip_variance, cfg.integrator)
        np.testing.assert_array_equal(inc, ref_inc, err_msg=f"[{t0}, {t1}]")
        np.testing.assert_array_equal(cov, ref_cov, err_msg=f"[{t0}, {t1}]")
    assert cov[0, 0] > 0 and abs(inc[0]) > 1.0
