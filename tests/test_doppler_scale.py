"""Doppler speed with the elevation-window bias modelled (backend/doppler_scale.py)."""

import numpy as np
import pytest

from mmwave_slam.backend.doppler_scale import DopplerSpeed, ElevationPrior, speed_given_yaw_rate
from mmwave_slam.configs.robot import load_robot
from mmwave_slam.frontend.config import DopplerConfig
from mmwave_slam.frontend.doppler import ego_motion_from_scan
from mmwave_slam.frontend.scan import MergedScan

WINDOW = (-0.2618, 0.0)     # rad, the thesis chirp's aoaFovCfg elevation window
SIGMA = 0.05                # rad, elevation noise


def _edge_elevations(rng, n, share_low=0.6, window=WINDOW):
    """True elevations piled up at the window's edges (as on the corridor), measured with noise and
    kept only inside the window (the TI aoaFovCfg filter): returns (true, measured)."""
    true = np.where(rng.random(6 * n + 20) < share_low, window[0], window[1])
    meas = true + rng.normal(0.0, SIGMA, len(true))
    keep = (meas >= window[0]) & (meas <= window[1])
    return true[keep][:n], meas[keep][:n]


def test_prior_recovers_edge_masses_and_the_expected_cosine():
    rng = np.random.default_rng(3)
    true, meas = _edge_elevations(rng, 20000)
    prior = ElevationPrior([WINDOW], SIGMA)
    for chunk in np.array_split(meas, 400):       # as online: a few points per scan
        prior.add(chunk, np.zeros(len(chunk), int))
    p, nodes = prior.true_distribution(0), prior.nodes[0]
    ratio = prior.add_and_ratio(meas, np.zeros(len(meas), int))
    assert p[nodes < WINDOW[0] + 0.04].sum() == pytest.approx(0.6, abs=0.03)   # lower edge (within ~1 sigma)
    assert p[nodes > WINDOW[1] - 0.04].sum() == pytest.approx(0.4, abs=0.03)   # upper edge
    assert p[(nodes > WINDOW[0] + 0.06) & (nodes < WINDOW[1] - 0.06)].sum() < 0.01   # nothing in between
    # the bias being removed: cos(e_m) is too large at the lower edge, E[cos el | e_m] is not
    zeros = np.zeros(len(meas), int)
    raw = np.mean(np.cos(meas) - np.cos(true))
    fixed = np.mean(prior.expected_cos(meas, zeros) - np.cos(true))
    binned = np.mean(ratio * np.cos(meas) - np.cos(true))
    assert raw > 2e-3
    assert abs(fixed) < 0.15 * raw
    assert abs(binned) < 0.15 * raw


def test_prior_skips_radars_without_window_and_ignores_nan():
    with pytest.raises(ValueError):
        ElevationPrior([WINDOW], 0.0)
    prior = ElevationPrior([WINDOW, (0.0, 0.0)], SIGMA)     # radar 1: a 2-D array, no elevation
    prior.add(np.array([np.nan, -0.1, -0.1, 0.0]), np.array([0, 0, 1, 1]))
    assert prior.counts[0].sum() == 1 and prior.counts[1].sum() == 0
    assert np.all(prior.add_and_ratio(np.array([-0.1, 0.0, np.nan, 0.5]), np.array([1, 1, 0, 0])) == 1.0)
    assert prior.counts.sum() == 1      # NaN, out-of-window and window-less points are not counted


def _scan(rng, robot, v, n_per_radar=40):
    """A merged scan of static points seen by every radar while the base drives at ``v`` m/s straight."""
    pts, origin, radar, dop = [], [], [], []
    for k, r in enumerate(robot.radars):
        ext = robot.extrinsic(r.name)
        true, meas = _edge_elevations(rng, n_per_radar)
        az = rng.uniform(-1.2, 1.2, n_per_radar)
        rng_m = rng.uniform(1.0, 3.0, n_per_radar)
        d_true = np.column_stack([np.cos(true) * np.cos(az), np.cos(true) * np.sin(az), np.sin(true)]) @ ext[:3, :3].T
        d_meas = np.column_stack([np.cos(meas) * np.cos(az), np.cos(meas) * np.sin(az), np.sin(meas)]) @ ext[:3, :3].T
        dop.append(-(d_true @ np.array([v, 0.0, 0.0])))           # static world, pure translation
        origin.append(np.broadcast_to(ext[:3, 3], (n_per_radar, 3)))
        pts.append(ext[:3, 3] + rng_m[:, None] * d_meas)
        radar.append(np.full(n_per_radar, k))
    n = n_per_radar * len(robot.radars)
    return MergedScan(0.0, np.vstack(pts), np.vstack(origin), np.concatenate(radar), np.concatenate(dop), np.zeros(n))


def test_corrected_speed_removes_the_elevation_bias():
    """Noise-free Doppler, edge-piled elevations: the plain solve is ~0.5 % low, the corrected one
    within 0.1 % after the prior has seen a few hundred scans."""
    robot = load_robot("thesis_3radar")
    cfg = DopplerConfig()
    rng = np.random.default_rng(7)
    model = DopplerSpeed(robot, SIGMA)
    plain, fixed = [], []
    for _ in range(300):
        scan = _scan(rng, robot, 0.5)
        fit = ego_motion_from_scan(scan, robot, cfg, rng)
        assert fit.ok
        plain.append(fit.params[0])
        fixed.append(model.speed(scan, fit)[0])
    plain, fixed = np.mean(plain[100:]), np.mean(fixed[100:])
    assert plain / 0.5 < 0.997
    assert fixed / 0.5 == pytest.approx(1.0, abs=1e-3)


def test_refused_fit_gives_no_speed():
    robot = load_robot("thesis_3radar")
    rng = np.random.default_rng(1)
    scan = _scan(rng, robot, 0.5, n_per_radar=1)
    fit = ego_motion_from_scan(scan, robot, DopplerConfig(), rng)
    assert not fit.ok
    assert DopplerSpeed(robot, SIGMA).speed(scan, fit) is None


def _one_radar_scan(rng, robot, v, w, n=60):
    """A scan of static points seen by the single front radar while the base drives at (v m/s, w rad/s)."""
    ext = robot.extrinsic(robot.radars[0].name)
    true, meas = _edge_elevations(rng, n, window=robot.radar_model(robot.radars[0].name).elevation_fov_rad)
    az = rng.uniform(-1.0, 1.0, n)
    rng_m = rng.uniform(1.0, 3.5, n)
    d_true = np.column_stack([np.cos(true) * np.cos(az), np.cos(true) * np.sin(az), np.sin(true)]) @ ext[:3, :3].T
    d_meas = np.column_stack([np.cos(meas) * np.cos(az), np.cos(meas) * np.sin(az), np.sin(meas)]) @ ext[:3, :3].T
    lever = ext[:3, 3]
    v_sensor = np.array([v - w * lever[1], w * lever[0], 0.0])
    dop = -(d_true @ v_sensor) + rng.normal(0.0, 0.01, n)
    return MergedScan(0.0, lever + rng_m[:, None] * d_meas, np.broadcast_to(lever, (n, 3)).copy(),
                      np.zeros(n, int), dop, np.zeros(n))


def test_one_radar_speed_with_the_wheel_yaw_rate():
    """turtlebot3_1radar (lever arm 0.07 m): the joint (v, w) solve is refused for its spread on every
    scan; v alone with w held at the wheels' rate is recovered, a wrong w moves it only through the
    lever arm, and the elevation correction applies to it as to the joint solve."""
    robot = load_robot("turtlebot3_1radar")
    cfg = DopplerConfig()
    rng = np.random.default_rng(11)
    levers = np.array([robot.extrinsic(r.name)[:3, 3] for r in robot.radars])
    res = np.array([robot.radar_model(r.name).velocity_resolution_mps for r in robot.radars])
    model = DopplerSpeed(robot, SIGMA)
    plain, fixed, wrong_w = [], [], []
    for _ in range(300):
        scan = _one_radar_scan(rng, robot, 0.2, 0.5)
        joint = ego_motion_from_scan(scan, robot, cfg, rng)
        assert not joint.ok and "spread" in joint.reason
        fit = speed_given_yaw_rate(scan, levers, res, 0.5, 1e-4, cfg, rng)
        assert fit.ok and fit.params.shape == (1,)
        assert fit.covariance[0, 0] > 0
        plain.append(fit.params[0])
        fixed.append(model.speed(scan, fit, 0.5)[0])
        wrong_w.append(speed_given_yaw_rate(scan, levers, res, 0.55, 1e-4, cfg, rng).params[0])
    assert model.speed(scan, fit, 0.5)[1] == 0.5            # w is returned as given
    plain, fixed, wrong_w = np.mean(plain[100:]), np.mean(fixed[100:]), np.mean(wrong_w[100:])
    assert abs(plain / 0.2 - 1.0) > 2e-3                    # the elevation-window bias, as with 3 radars
    assert fixed / 0.2 == pytest.approx(1.0, abs=1e-3)
    assert abs(wrong_w - plain) < 3e-3                      # 10 % yaw-rate error: < 1.5 % of v (lever 0.07 m)


def test_speed_only_fit_refuses_too_few_points():
    robot = load_robot("turtlebot3_1radar")
    rng = np.random.default_rng(2)
    scan = _one_radar_scan(rng, robot, 0.2, 0.0, n=3)
    fit = speed_given_yaw_rate(scan, np.zeros((1, 3)), np.array([0.1]), 0.0, 0.0, DopplerConfig(), rng)
    assert not fit.ok and "too few" in fit.reason


def test_compiled_em_step_equals_the_einsum_form():
    """add_and_ratio (one compiled kernel) = the former numpy histogram + einsum EM step, scan by scan:
    counts exactly, weights, table and ratios to rounding (three radars, one without a window)."""
    rng = np.random.default_rng(4)
    prior = ElevationPrior([WINDOW, (-0.3, 0.1), (0.0, 0.0)], SIGMA)
    counts, w, table = prior.counts.copy(), prior.weights.copy(), np.ones_like(prior.counts)
    bins = prior.counts.shape[1]
    for _ in range(60):
        n = int(rng.integers(0, 40))
        radar = rng.integers(0, 3, n)
        e_m = rng.uniform(-0.35, 0.15, n)
        e_m[rng.random(n) < 0.05] = np.nan
        got = prior.add_and_ratio(e_m, radar)
        pos = (e_m - prior._lo[radar]) / prior._width[radar]                  # the former numpy form
        ok = (pos >= 0.0) & (pos <= bins) & prior.active[radar]
        idx = np.minimum(pos[ok].astype(np.int64), bins - 1)
        counts += np.bincount(radar[ok] * bins + idx, minlength=3 * bins).reshape(3, bins)
        denom = np.maximum(np.einsum("rbk,rk->rb", prior._bin_lik, w), 1e-300)
        table = np.einsum("rbk,rk->rb", prior._bin_lik, w * prior._cos) / denom / prior._centre_cos
        totals = counts.sum(axis=1, keepdims=True)
        w = np.where(totals > 0, w * np.einsum("rb,rbk->rk", counts / denom, prior._bin_lik) / np.maximum(totals, 1.0), w)
        want = np.ones(n)
        want[ok] = table[radar[ok], idx]
        np.testing.assert_array_equal(prior.counts, counts)
        np.testing.assert_allclose(prior.weights, w, rtol=1e-12, atol=1e-300)
        np.testing.assert_allclose(got, want, rtol=1e-12)
    assert prior.counts[2].sum() == 0 and prior.counts[:2].sum() > 300
    with pytest.raises(IndexError):
        prior.add(np.array([-0.1]), np.array([3]))
    assert prior.counts.sum() == counts.sum()                                  # nothing counted
