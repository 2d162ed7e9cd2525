"""Online wheel calibration (backend/calibration.py): recovers known scales from noisy ICP/wheel pairs
with outliers, stays at its prior when ICP is degenerate, and drives the SLAM pipeline's wheel steps."""

from __future__ import annotations

import numpy as np
import pytest

from mmwave_slam.backend.calibration import WheelCalibration
from mmwave_slam.backend.config import WheelCalibrationConfig
from mmwave_slam.backend.pipeline import SlamPipeline
from mmwave_slam.configs import ConfigError
from mmwave_slam.configs.robot import load_robot
from mmwave_slam.eval.slam_config import load_slam_config
from mmwave_slam.frontend.icp import IcpStep
from mmwave_slam.io.events import LaserScan, OdometryPose


def _step(delta, cov, ok=True) -> IcpStep:
    z = np.zeros(3)
    return IcpStep(0.0, 0.1, ok, "" if ok else "poor_overlap", np.asarray(delta, float), np.asarray(cov, float),
                   z, z, np.eye(3), 100, 100, 1.0, 0.0)


def _pairs(rng, n, k_t, k_yaw, icp_cov, outlier_share=0.0):
    """Wheel increments (forward 0.05-0.2 m, yaw +-0.15 rad) and ICP increments of the true motion."""
    fwd = rng.uniform(0.05, 0.2, n)
    yaw = rng.uniform(-0.15, 0.15, n)
    wheel = np.column_stack([fwd * np.cos(yaw / 2), fwd * np.sin(yaw / 2), yaw])
    true = wheel * np.array([k_t, k_t, k_yaw])
    icp = true + rng.multivariate_normal(np.zeros(3), icp_cov, n)
    bad = rng.random(n) < outlier_share
    icp[bad, :2] += rng.choice([-1, 1], (bad.sum(), 2)) * rng.uniform(0.1, 0.3, (bad.sum(), 2))
    icp[bad, 2] += rng.choice([-1, 1], bad.sum()) * rng.uniform(0.1, 0.3, bad.sum())
    return wheel, icp, bad


def _wheel_cov(d):
    """Wheel covariance growing with travel: 1 % of the step along x/y, 2 % of the yaw (+ floor)."""
    s = np.hypot(d[0], d[1])
    return np.diag([(0.01 * s) ** 2 + 1e-8, (0.01 * s) ** 2 + 1e-8, (0.02 * abs(d[2])) ** 2 + 1e-8])


@pytest.mark.parametrize("k_t,k_yaw", [(1.008, 1.008 / 0.985), (0.985, 0.985 / 1.01)])
def test_recovers_known_scales_with_noise_and_outliers(k_t, k_yaw):
    rng = np.random.default_rng(7)
    icp_cov = np.diag([0.004 ** 2, 0.004 ** 2, 0.003 ** 2])
    wheel, icp, bad = _pairs(rng, 600, k_t, k_yaw, icp_cov, outlier_share=0.1)
    cal = WheelCalibration(WheelCalibrationConfig(icp_translation=True))
    for i, (w, m) in enumerate(zip(wheel, icp)):
        cal.update(w, _wheel_cov(w), _step(m, icp_cov), 0.1 * i)
    r = cal.report()
    assert abs(r["translation_scale"] - k_t) < max(4 * r["translation_sigma"], 1e-3)
    assert abs(r["yaw_scale"] - k_yaw) < max(4 * r["yaw_sigma"], 2e-3)
    assert r["translation_sigma"] < 2.5e-3 and r["yaw_sigma"] < 4e-3
    assert r["translation_outliers"] >= 0.8 * bad.sum() and r["translation_outliers"] <= 1.3 * bad.sum()
    assert r["translation_confident_since_s"] is not None and r["translation_confident_since_s"] < 45.0
    # applied: J delta, J C J^T (+ the scale's own variance along the translation)
    kt, vt, ky, vy = cal.scales()
    d, c = cal.apply([0.2, 0.01, 0.1], np.diag([1e-4, 1e-4, 1e-4]))
    np.testing.assert_allclose(d, [0.2 * kt, 0.01 * kt, 0.1 * ky], rtol=1e-12)
    assert c[0, 0] == pytest.approx(1e-4 * kt ** 2 + vt * 0.04, rel=1e-9)
    assert c[2, 2] == pytest.approx(1e-4 * ky ** 2 + vy * 0.01, rel=1e-9)


def test_degenerate_icp_everywhere_keeps_the_prior():
    """A featureless corridor: ICP variance at its 1 m^2 cap along the motion and its forward value
    arbitrary (here 20 % off): the scale stays at the prior, its sigma stays large, nothing is applied."""
    rng = np.random.default_rng(3)
    cal = WheelCalibration(WheelCalibrationConfig(icp_translation=True))
    cov = np.diag([1.0, 0.003 ** 2, 0.002 ** 2])
    for i in range(2000):
        w = np.array([rng.uniform(0.05, 0.2), 0.0, rng.normal(0, 0.002)])
        m = w * np.array([1.2, 1.0, 1.0]) + [0.0, rng.normal(0, 0.003), rng.normal(0, 0.002)]
        cal.update(w, _wheel_cov(w), _step(m, cov), 0.1 * i)
    r = cal.report()
    assert r["translation_scale"] == 1.0 and r["translation_sigma"] == pytest.approx(0.05)
    assert r["translation_degenerate"] == 2000 and r["translation_steps"] == 0
    assert r["yaw_steps"] == 0 and r["yaw_scale"] == 1.0       # straight corridor: no yaw information
    assert cal.scales() == (1.0, 0.0, 1.0, 0.0)
    d, c = cal.apply([0.1, 0.0, 0.0], np.eye(3) * 1e-4)
    np.testing.assert_array_equal(d, [0.1, 0.0, 0.0])


def test_doppler_speeds_give_the_scales():
    """Doppler (v, w) = (k_t v_wheel, k_yaw w_wheel) + noise, 5 % outliers (moving crowd)."""
    rng = np.random.default_rng(11)
    k_t, k_yaw = 0.985, 0.985 / 1.01
    cal = WheelCalibration(WheelCalibrationConfig(doppler_yaw=True))
    cov = np.diag([0.02 ** 2, 0.03 ** 2])
    for i in range(1500):
        wheel = np.array([rng.uniform(0.0, 0.5), rng.uniform(-0.8, 0.8)])
        dop = wheel * [k_t, k_yaw] + rng.multivariate_normal(np.zeros(2), cov)
        if rng.random() < 0.05:
            dop[0] += rng.choice([-1, 1]) * rng.uniform(0.2, 0.5)
        cal.update_velocity(wheel, np.diag([1e-4, 1e-4]), dop, cov, 0.1 * i)
    r = cal.report()
    assert abs(r["translation_scale"] - k_t) < 4 * r["translation_sigma"] and r["translation_sigma"] < 3e-3
    assert abs(r["yaw_scale"] - k_yaw) < 4 * r["yaw_sigma"] and r["yaw_sigma"] < 3e-3
    assert 40 < r["translation_outliers"] < 120
    assert cal.scales()[0] == r["translation_scale"]


def test_failed_icp_disabled_config_and_bad_numbers_change_nothing():
    icp_cov = np.diag([1e-5, 1e-5, 1e-5])
    off = WheelCalibration(WheelCalibrationConfig(enabled=False))
    failed = WheelCalibration(WheelCalibrationConfig(icp_translation=True))
    nan = WheelCalibration(WheelCalibrationConfig(icp_translation=True))
    for i in range(100):
        w = np.array([0.1, 0.0, 0.05])
        off.update(w, _wheel_cov(w), _step(w * 1.05, icp_cov), i)
        failed.update(w, _wheel_cov(w), _step(w * 1.05, icp_cov, ok=False), i)
        nan.update(w, _wheel_cov(w), _step([np.nan, 0, 0], icp_cov), i)
    for cal in (off, failed, nan):
        assert cal.report()["translation_steps"] == 0 and cal.scales() == (1.0, 0.0, 1.0, 0.0)


def test_config_rejects_unknown_keys_and_bad_values():
    with pytest.raises(ValueError):
        WheelCalibrationConfig(prior_sigma=0.0)
    with pytest.raises(ValueError):
        WheelCalibrationConfig(scale=1.0)
    cfg = load_slam_config()
    assert cfg.backend.kinematics.calibration.enabled


def test_bad_calibration_key_in_yaml_is_a_config_error(tmp_path):
    text = "backend:\n  kinematics:\n    calibration:\n      prior_sigma: -1\n"
    path = tmp_path / "slam.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="prior_sigma"):
        load_slam_config(path)


def _room_run(odom_scale: float, half_width: float, end_walls: bool, **calibration):
    """A laser robot driving 3 m along x at 0.3 m/s between walls y = +-half_width (and end walls
    x = -2, 4 when ``end_walls``); its odometry reports ``odom_scale`` x the true motion."""
    robot = load_robot("carmen_lidar")
    cfg = load_slam_config()
    cal = cfg.backend.kinematics.calibration.model_copy(update=calibration)
    kin = cfg.backend.kinematics.model_copy(update={"calibration": cal})
    cfg.backend = cfg.backend.model_copy(update={"kinematics": kin})
    pipe = SlamPipeline(robot, cfg, np.random.default_rng(0))
    angles = -np.pi / 2 + np.arange(181) * np.pi / 180
    c, s = np.cos(angles), np.sin(angles)
    for k in range(100):
        t, x = 0.1 * k, 0.03 * k
        pipe.process(OdometryPose(t, odom_scale * x, 0.0, 0.0))
        with np.errstate(divide="ignore"):
            side = np.where(s > 0, half_width / s, np.where(s < 0, -half_width / s, np.inf))
            ends = np.where(c > 0, (4.0 - x) / c, np.where(c < 0, (-2.0 - x) / c, np.inf))
        r = np.minimum(side, ends) if end_walls else side
        r = np.where(r < 8.0, r, np.inf)
        pipe.process(LaserScan(t, "laser", -np.pi / 2, np.pi / 180, r))
    poses = pipe.finish()
    return pipe, poses


def test_pipeline_learns_the_scale_in_a_room_and_not_in_a_corridor():
    """Odometry 4 % short (laser robot, no Doppler). Closed room: ICP pulls the scale from the prior
    toward 1.04 (only ~20 steps of 0.15 m with the conservative ICP covariance, so the 5 % prior still
    weighs; applied here from a loose confidence) and the wheel steps of the graph and the ICP prior are
    scaled. Two parallel walls only (degenerate along x): no step is used, the prior stays."""
    pipe, _ = _room_run(1 / 1.04, 2.0, end_walls=True, confident_sigma=0.05, min_samples=5,
                        icp_translation=True)
    r = pipe.frontend.calibration.report()
    assert r["translation_steps"] >= 15 and r["translation_degenerate"] == 0
    assert 1.015 < r["translation_scale"] < 1.045 and r["translation_applied"] == r["translation_scale"]
    prev, late = pipe.frontend.candidates[-2:]
    raw = late.odom[0] - prev.odom[0]                        # odometry increment (straight along x)
    # graph factor: scaled by the estimate of the step before (the last step updates it after use)
    assert 1.015 < late.wheel_delta[0] / raw < 1.045
    assert late.wheel_delta[0] / raw == pytest.approx(r["translation_scale"], abs=3e-3)
    assert late.icp.wheel_delta[0] == pytest.approx(late.wheel_delta[0], rel=1e-12)      # ICP prior
    assert not any(k.startswith("calibration_") for k in pipe.frontend.counts)   # metrics.json has its own key
    corridor, _ = _room_run(1 / 1.04, 1.0, end_walls=False, confident_sigma=0.05,
                             min_samples=5, icp_translation=True)
    rc = corridor.frontend.calibration.report()
    assert rc["translation_steps"] == 0 and rc["translation_degenerate"] >= 15
    assert rc["translation_scale"] == 1.0 and rc["translation_applied"] == 1.0
    last = corridor.frontend.candidates[-1]
    assert last.wheel_delta[0] == pytest.approx(last.odom[0] - corridor.frontend.candidates[-2].odom[0], rel=1e-12)


def test_scalar_update_equals_the_matrix_form():
    """The 1-D update (Doppler samples, ICP yaw) in scalars = the former 1 x 1 matrix form: the same
    accept/reject decisions and sums to rounding, outliers and bad numbers included."""
    rng = np.random.default_rng(5)
    cfg = WheelCalibrationConfig(doppler_yaw=True, min_samples=10)
    cal = WheelCalibration(cfg)
    ref = {"translation": cal.translation.__class__(**vars(cal.translation)),
           "yaw": cal.yaw.__class__(**vars(cal.yaw))}
    floor = np.square(cfg.doppler_sigma_floor)

    def matrix_add(s, w, meas, meas_cov, wheel_cov):       # the former WheelCalibration._add, verbatim
        k, f = s.estimate, s.factor
        resid_cov = meas_cov + k ** 2 * wheel_cov
        resid = meas - k * w
        gate_cov = f * resid_cov + np.outer(w, w) / s.information
        if float(resid @ np.linalg.solve(gate_cov, resid)) > cfg.gate_chi2_1dof:
            s.outliers += 1
            return
        lam_w = np.linalg.solve(resid_cov, w)
        s.s_ww += float(w @ lam_w)
        s.s_wm += float(meas @ lam_w)
        s.s_mm += float(meas @ np.linalg.solve(resid_cov, meas))
        s.dof += len(w)
        s.accepted += 1

    for i in range(400):
        wheel = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-1.0, 1.0)])
        cw = np.diag(rng.uniform(1e-5, 1e-3, 2))
        cd = np.diag(rng.uniform(1e-4, 1e-3, 2))
        dop = wheel * [1.01, 0.98] + rng.normal(0.0, 0.02, 2) + (rng.random(2) < 0.1) * rng.uniform(0.3, 0.6, 2)
        cal.update_velocity(wheel, cw, dop, cd, 0.1 * i)
        if abs(wheel[0]) >= cfg.min_speed:
            matrix_add(ref["translation"], wheel[:1], dop[:1], cd[:1, :1] + floor[0], cw[:1, :1])
        if abs(wheel[1]) >= cfg.min_yaw_rate:
            matrix_add(ref["yaw"], wheel[1:], dop[1:], cd[1:, 1:] + floor[1], cw[1:, 1:])
    cal.update_velocity([0.5, np.nan], np.eye(2), [0.5, 0.1], np.eye(2), 99.0)    # non-finite: ignored
    for name in ("translation", "yaw"):
        got, want = getattr(cal, name), ref[name]
        assert (got.accepted, got.outliers, got.dof) == (want.accepted, want.outliers, want.dof)
        assert got.outliers > 10 and got.accepted > 100
        for field in ("s_ww", "s_wm", "s_mm"):
            assert getattr(got, field) == pytest.approx(getattr(want, field), rel=1e-12)
        assert got.moments() == (got.factor, got.information, got.estimate)
