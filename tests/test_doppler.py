"""Doppler ego-velocity (frontend/doppler.py): exact recovery, outliers, refusals, real bag, sim people."""

from __future__ import annotations

import numpy as np
import pytest

from mmwave_slam.configs import ConfigError, validate
from mmwave_slam.configs.robot import load_robot
from mmwave_slam.frontend import doppler as dp
from mmwave_slam.frontend.config import DopplerConfig, FrontendConfig, load_frontend_config
from mmwave_slam.frontend.scan import MergedScan
from mmwave_slam.io.events import RadarFrame

CFG = load_frontend_config().doppler
RES = 0.44  # m/s, the thesis IWR1843AOP chirp's velocity resolution (io/ti_chirp.py)


def directions(n: int, rng: np.random.Generator, az: float = 1.2, el: float = 0.4) -> np.ndarray:
    a, e = rng.uniform(-az, az, n), rng.uniform(-el, el, n)
    return np.column_stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def radar_points(d: np.ndarray, v_sensor: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """N x 5 points along unit directions d at 0.5-4 m with the static-world Doppler -(d . v)."""
    r = rng.uniform(0.5, 4.0, len(d))[:, None]
    return np.column_stack([d * r, -(d @ v_sensor), np.full(len(d), 20.0)])


@pytest.mark.parametrize("model,v", [("3d", np.array([0.7, -0.3, 0.1])), ("planar", np.array([0.45, 0.2, 0.0]))])
def test_single_radar_exact_recovery(model: str, v: np.ndarray) -> None:
    rng = np.random.default_rng(3)
    cfg = CFG.model_copy(update={"single_radar_model": model})
    fit = dp.sensor_velocity(radar_points(directions(40, rng), v, rng), RES, cfg, rng)
    assert fit.ok, fit.reason
    np.testing.assert_allclose(fit.params, v[:len(fit.params)], atol=1e-9)
    assert len(fit.params) == (3 if model == "3d" else 2)
    assert fit.inlier_fraction == 1.0 and not fit.moving.any()
    assert np.all(np.linalg.eigvalsh(fit.covariance) > 0)


def test_sign_convention_matches_simulator() -> None:
    """Driving towards a wall straight ahead: the wall approaches, Doppler < 0 (TI: + = away)."""
    rng = np.random.default_rng(0)
    ahead = np.array([[1.0, 0.0, 0.0], [0.9, 0.4, 0.0], [0.9, -0.4, 0.0]] * 3)
    pts = radar_points(ahead / np.linalg.norm(ahead, axis=1, keepdims=True), np.array([0.5, 0, 0]), rng)
    assert np.all(pts[:, 3] < 0)
    fit = dp.sensor_velocity(pts, RES, CFG, rng)
    assert fit.ok and fit.params[0] == pytest.approx(0.5, abs=1e-9)


def frames_for(robot, v: float, w: float, rng: np.random.Generator, n: int = 30, vy: float = 0.0):
    """One synthetic frame per radar of ``robot`` for base motion (v, w, vy), noise-free."""
    frames = []
    for radar in robot.radars:
        ext = robot.extrinsic(radar.name)
        v_s = ext[:3, :3].T @ dp.sensor_velocity_in_base(np.array([v, w, vy]), ext[:3, 3])
        frames.append(RadarFrame(0.0, radar.name, radar_points(directions(n, rng, el=0.2), v_s, rng)))
    return frames


@pytest.mark.parametrize("lateral", [False, True])
def test_multi_radar_exact_recovery(lateral: bool) -> None:
    robot = load_robot("thesis_3radar")
    rng = np.random.default_rng(5)
    vy = 0.12 if lateral else 0.0
    cfg = CFG.model_copy(update={"estimate_lateral": lateral})
    fit, frame_of = dp.ego_motion_from_frames(frames_for(robot, 0.42, -0.65, rng, vy=vy), robot, cfg, rng)
    assert fit.ok, fit.reason
    expected = [0.42, -0.65, vy] if lateral else [0.42, -0.65]
    np.testing.assert_allclose(fit.params, expected, atol=1e-9)
    assert fit.covariance.shape == (len(expected),) * 2
    assert np.array_equal(np.unique(frame_of), [0, 1, 2])


def test_single_radar_cannot_see_rotation_but_three_radars_do() -> None:
    """Pure rotation: the front radar alone sees only its lever-arm speed; the joint fit gets w."""
    robot = load_robot("thesis_3radar")
    rng = np.random.default_rng(8)
    frames = frames_for(robot, 0.0, 0.8, rng)
    fit, _ = dp.ego_motion_from_frames(frames, robot, CFG, rng)
    np.testing.assert_allclose(fit.params, [0.0, 0.8], atol=1e-9)
    front = dp.sensor_velocity(frames[0].points, RES, CFG, rng)
    lever = robot.extrinsic("front")[:3, 3]
    np.testing.assert_allclose(front.params, [0.0, 0.8 * lever[0]], atol=1e-9)


def test_thirty_percent_outliers() -> None:
    rng = np.random.default_rng(11)
    v = np.array([0.6, -0.25, 0.0])
    pts = radar_points(directions(100, rng), v, rng)
    pts[:, 3] += rng.normal(0.0, 0.2 * RES, len(pts))          # the simulator's Doppler noise
    bad = rng.random(len(pts)) < 0.3
    offset = rng.choice([-1, 1], bad.sum()) * rng.uniform(2 * RES, 3.0, bad.sum())
    pts[bad, 3] += offset
    fit = dp.sensor_velocity(pts, RES, CFG, rng)
    assert fit.ok, fit.reason
    assert np.abs(fit.params - v[:2]).max() < 0.05
    assert fit.moving[bad].mean() > 0.95                         # outliers flagged as moving
    assert fit.moving[~bad].mean() < 0.03 and fit.inliers[~bad].mean() > 0.97
    sigma = np.sqrt(np.diag(fit.covariance))
    assert np.all(sigma < 0.05) and np.all(sigma > 1e-3)


def test_reproducible_with_seed() -> None:
    rng = np.random.default_rng(2)
    pts = radar_points(directions(30, rng), np.array([0.3, 0.1, 0.0]), rng)
    pts[:8, 3] = rng.uniform(-3, 3, 8)
    a = dp.sensor_velocity(pts, RES, CFG, np.random.default_rng(7))
    b = dp.sensor_velocity(pts, RES, CFG, np.random.default_rng(7))
    assert np.array_equal(a.params, b.params) and np.array_equal(a.inliers, b.inliers)


def test_refusals() -> None:
    rng = np.random.default_rng(1)
    v = np.array([0.5, 0.0, 0.0])
    few = dp.sensor_velocity(radar_points(directions(3, rng), v, rng), RES, CFG, rng)
    assert not few.ok and few.reason.startswith("too few points") and np.isnan(few.residuals).all()
    line = np.tile([[0.9, 0.1, 0.0]], (20, 1)) / np.hypot(0.9, 0.1)
    same = dp.sensor_velocity(radar_points(line, v, rng), RES, CFG, rng)
    assert not same.ok and "degenerate" in same.reason
    narrow = dp.sensor_velocity(radar_points(directions(20, rng, az=0.05, el=0.0), v, rng), RES, CFG, rng)
    assert not narrow.ok and "degenerate" in narrow.reason
    noise = rng.uniform(-3, 3, (40, 1))                          # no consensus at all
    junk = np.column_stack([directions(40, rng) * 2.0, noise, np.zeros(40)])
    refused = dp.sensor_velocity(junk, RES, CFG.model_copy(update={"min_inlier_fraction": 0.6}), rng)
    assert not refused.ok and refused.reason.startswith("too few inliers")
    with pytest.raises(ValueError, match="N x 5"):
        dp.sensor_velocity(np.zeros((4, 3)), RES, CFG, rng)
    with pytest.raises(ValueError, match="resolution"):
        dp.sensor_velocity(radar_points(directions(9, rng), v, rng), 0.0, CFG, rng)
    empty, _ = dp.ego_motion_from_frames([], load_robot("thesis_3radar"), CFG, rng)
    assert not empty.ok


def test_invalid_points_are_kept_but_not_used() -> None:
    rng = np.random.default_rng(4)
    pts = radar_points(directions(20, rng), np.array([0.4, 0.1, 0.0]), rng)
    pts[0, :3] = 0.0                                             # zero range: no direction
    pts[1, 3] = np.nan
    fit = dp.sensor_velocity(pts, RES, CFG, rng)
    assert fit.ok and list(np.flatnonzero(~fit.valid)) == [0, 1]
    assert not fit.inliers[:2].any() and not fit.moving[:2].any() and np.isnan(fit.residuals[:2]).all()
    np.testing.assert_allclose(fit.params, [0.4, 0.1], atol=1e-9)


def test_merged_scan_flags_moving_points() -> None:
    robot = load_robot("thesis_3radar")
    rng = np.random.default_rng(9)
    frames = frames_for(robot, 0.5, 0.3, rng, n=20)
    parts = []
    for k, frame in enumerate(frames):
        ext = robot.extrinsic(frame.sensor)
        pts = frame.points[:, :3] @ ext[:3, :3].T + ext[:3, 3]
        n = len(pts)
        parts.append(MergedScan(0.0, pts, np.tile(ext[:3, 3], (n, 1)), np.full(n, k), frame.points[:, 3].copy(),
                                frame.points[:, 4].copy()))
    scan = MergedScan.concatenate(0.0, parts)
    scan.doppler[[3, 30]] += 1.5                                 # two walking people
    synthetic = np.zeros(len(scan), bool)
    synthetic[50] = True
    scan = MergedScan(scan.t, scan.points, scan.origin, scan.radar, scan.doppler, scan.snr, synthetic=synthetic)
    fit = dp.ego_motion_from_scan(scan, robot, CFG, rng)
    assert fit.ok and not fit.valid[50]
    np.testing.assert_allclose(fit.params, [0.5, 0.3], atol=1e-9)
    flagged = dp.flag_moving(scan, fit)
    assert list(np.flatnonzero(flagged.moving)) == [3, 30]
    assert len(flagged.select(~flagged.moving)) == len(scan) - 2


def test_config_rejects_unknown_key() -> None:
    with pytest.raises(ConfigError, match="doppler.inlier_treshold_bins"):
        validate(FrontendConfig, {"doppler": {"inlier_treshold_bins": 1.0}}, "test")
    assert isinstance(CFG, DopplerConfig) and CFG.single_radar_model == "planar"


def test_real_bag_speed_plausible(shared_data) -> None:
    from mmwave_slam.eval.doppler_report import bag_report

    cfg = CFG.model_copy(update={"single_radar_model": "3d"})
    rep = bag_report(shared_data / "rosbag" / "ti_mmwave_rospkg_demo.bag", cfg, seed=0, still_gyro=0.05)
    s = rep["summary"]
    assert s["frames"] == 412
    assert s["velocity_bin_mps"] == pytest.approx(0.1249, abs=5e-4)
    assert s["solved_fraction"] > 0.97
    assert s["speed_max"] < 2.0                                  # hand-held platform
    assert s["frame_change_p95"] < 0.35                          # smooth: m/s per 0.1 s frame
    assert s["still_frames"] > 100 and s["still_speed_p95"] < s["velocity_bin_mps"]
    assert s["moving_speed_p50"] > 0.5                           # it does see the walk
    assert s["inlier_fraction_median"] > 0.9


def test_sim_people_flagged_walls_kept() -> None:
    from mmwave_slam.eval.doppler_report import sim_report
    from mmwave_slam.sim.simulator import simulate
    from mmwave_slam.sim.world import load_world

    robot, world = load_robot("thesis_3radar"), load_world("thesis_corridor")
    run = simulate(world, robot, 20.0, seed=3, people=4)
    rep = sim_report(run, world, robot, load_frontend_config(), seed=0, margin=0.2)
    assert rep["refused_windows"] <= 0.02 * rep["windows"]
    assert rep["v_rmse_mps"] < 0.04 and rep["w_rmse_radps"] < 0.06
    assert rep["clear_person_points"] > 50
    assert rep["clear_person_flag_rate"] > 0.85                 # radial speed > 1.5 x the moving gate
    assert rep["person_flag_rate"] > 0.6                         # all person points, tangential walkers too
    assert rep["wall_points"] > 5000 and rep["wall_false_flag_rate"] < 0.02


def test_closed_form_spread_and_normal_solve_match_svd_and_lstsq():
    """The 2 x 2 closed-form spread equals the SVD's smallest singular value / sqrt(N); the normal
    equations equal lstsq on full-rank systems and fall back to it on singular ones."""
    from mmwave_slam.frontend.small_linalg import normal_solve, spread
    rng = np.random.default_rng(5)
    for p in (2, 3):
        for _ in range(50):
            a = rng.normal(size=(int(rng.integers(p + 1, 60)), p)) * rng.uniform(0.01, 3.0, p)
            b = rng.normal(size=len(a))
            svd = np.linalg.svd(a, compute_uv=False)[-1] / np.sqrt(len(a))
            assert spread(a.T @ a, len(a)) == pytest.approx(svd, rel=1e-9, abs=1e-12)
            np.testing.assert_allclose(normal_solve(a, b), np.linalg.lstsq(a, b, rcond=None)[0], rtol=1e-9, atol=1e-12)
    singular = np.ones((5, 2))
    np.testing.assert_allclose(normal_solve(singular, np.arange(5.0)), np.linalg.lstsq(singular, np.arange(5.0), rcond=None)[0])


def _crowded_scan(rng: np.random.Generator, v: float, w: float):
    """Design rows, Doppler and outlier mask of a 3-radar scan: 60 static points with the simulator's
    noise plus 25 % walkers 1.5-3 bins off, for base motion (v, w)."""
    robot = load_robot("thesis_3radar")
    fit_frames = frames_for(robot, v, w, rng, n=20)
    dirs, levers, dop = [], [], []
    for frame in fit_frames:
        ext = robot.extrinsic(frame.sensor)
        dirs.append(dp.unit_directions(frame.points[:, :3]) @ ext[:3, :3].T)
        levers.append(np.broadcast_to(ext[:3, 3], (len(frame.points), 3)))
        dop.append(frame.points[:, 3])
    dirs, levers, dop = np.vstack(dirs), np.vstack(levers), np.concatenate(dop)
    dop = dop + rng.normal(0.0, 0.2 * RES, len(dop))
    bad = rng.random(len(dop)) < 0.25
    dop[bad] += rng.choice([-1, 1], bad.sum()) * rng.uniform(1.5 * RES, 3 * RES, bad.sum())
    return dirs, levers, dop, bad


def test_wheel_seeded_solve_matches_ransac_and_draws_nothing() -> None:
    """A prediction within its tolerance gives the RANSAC result (same inliers, same least squares)
    without touching the generator; a 5 % mis-scaled prediction gives the very same solve (the gate
    is re-centred on the Doppler solution), so the wheel scale cannot leak into the calibration."""
    rng = np.random.default_rng(21)
    dirs, levers, dop, bad = _crowded_scan(rng, 0.5, 0.3)
    ransac = dp.ego_motion(dirs, levers, dop, RES, CFG, np.random.default_rng(1))
    assert ransac.ok and not ransac.predicted
    gen = np.random.default_rng(1)
    state = gen.bit_generator.state
    for scale in (1.0, 1.05, 0.95):
        fit = dp.ego_motion(dirs, levers, dop, RES, CFG, gen, prediction=np.array([0.5, 0.3]) * scale)
        assert fit.predicted and fit.ok
        np.testing.assert_array_equal(fit.params, ransac.params)
        np.testing.assert_array_equal(fit.moving, ransac.moving)
        np.testing.assert_array_equal(fit.covariance, ransac.covariance)
    assert gen.bit_generator.state == state                       # no random draws
    assert fit.moving[bad].mean() > 0.9 and fit.moving[~bad].mean() < 0.05


def test_wheel_seeded_solve_falls_back_to_ransac_when_the_wheels_are_wrong() -> None:
    """Stalled wheels (prediction 0 while driving at 0.9 m/s: ~2 bins off everywhere) explain too
    few points: the solve is RANSAC's, as without a prediction."""
    rng = np.random.default_rng(22)
    dirs, levers, dop, _ = _crowded_scan(rng, 0.9, 0.0)
    fit = dp.ego_motion(dirs, levers, dop, RES, CFG, np.random.default_rng(3), prediction=np.zeros(2))
    ransac = dp.ego_motion(dirs, levers, dop, RES, CFG, np.random.default_rng(3))
    assert fit.ok and not fit.predicted
    np.testing.assert_array_equal(fit.params, ransac.params)
    assert abs(fit.params[0] - 0.9) < 0.05
    loose = CFG.model_copy(update={"prediction_min_fraction": 0.0})   # the count alone would accept it
    assert not dp.ego_motion(dirs, levers, dop, RES, loose, np.random.default_rng(3), prediction=np.zeros(2)).predicted


def test_wheel_seeded_lateral_solve_takes_a_two_component_prediction():
    """With estimate_lateral the wheels' (v, w) predicts v_y = 0; the solve still finds v_y."""
    robot = load_robot("thesis_3radar")
    rng = np.random.default_rng(6)
    cfg = CFG.model_copy(update={"estimate_lateral": True})
    frames = frames_for(robot, 0.42, -0.65, rng, vy=0.05)
    fit, _ = dp.ego_motion_from_frames(frames, robot, cfg, rng)
    dirs = np.vstack([dp.unit_directions(f.points[:, :3]) @ robot.extrinsic(f.sensor)[:3, :3].T for f in frames])
    levers = np.vstack([np.broadcast_to(robot.extrinsic(f.sensor)[:3, 3], (len(f.points), 3)) for f in frames])
    dop = np.concatenate([f.points[:, 3] for f in frames])
    seeded = dp.ego_motion(dirs, levers, dop, RES, cfg, rng, prediction=np.array([0.42, -0.65]))
    assert seeded.predicted
    np.testing.assert_allclose(seeded.params, [0.42, -0.65, 0.05], atol=1e-9)
    np.testing.assert_allclose(seeded.params, fit.params, atol=1e-12)


def test_scan_ego_motion_equals_ego_motion_on_the_same_rows():
    """ScanEgoMotion (per-radar lever arms and gates, compiled rows) = ego_motion on per-point rows:
    seeded and RANSAC, synthetic points invalid, the caller's directions untouched; a radar index past
    the robot's radars is an IndexError."""
    robot = load_robot("thesis_3radar")
    rng = np.random.default_rng(12)
    frames = frames_for(robot, 0.4, 0.2, rng, n=25)
    parts = []
    for k, frame in enumerate(frames):
        ext = robot.extrinsic(frame.sensor)
        n = len(frame.points)
        parts.append(MergedScan(0.0, frame.points[:, :3] @ ext[:3, :3].T + ext[:3, 3], np.tile(ext[:3, 3], (n, 1)),
                                np.full(n, k), frame.points[:, 3] + rng.normal(0.0, 0.05, n), np.zeros(n)))
    scan = MergedScan.concatenate(0.0, parts)
    scan.doppler[:6] += 1.2
    synthetic = np.zeros(len(scan), bool)
    synthetic[[7, 40]] = True
    scan = MergedScan(0.0, scan.points, scan.origin, scan.radar, scan.doppler, scan.snr, synthetic=synthetic)
    dirs = dp.scan_directions(scan)
    kept = dirs.copy()
    lever = np.array([robot.extrinsic(r.name)[:3, 3] for r in robot.radars])[scan.radar]
    res = dp.radar_resolutions(robot, CFG)[scan.radar]
    masked = dirs.copy()
    masked[synthetic] = np.nan
    solver = dp.ScanEgoMotion(robot, CFG)
    for prediction in (np.array([0.4, 0.2]), None):
        fit = solver(scan, np.random.default_rng(3), prediction, dirs)
        ref = dp.ego_motion(masked, lever, scan.doppler, res, CFG, np.random.default_rng(3), prediction)
        assert fit.ok and fit.predicted == (prediction is not None) and not fit.valid[[7, 40]].any()
        for name in ("params", "covariance", "valid", "inliers", "moving"):
            np.testing.assert_array_equal(getattr(fit, name), getattr(ref, name))
        np.testing.assert_array_equal(fit.residuals, ref.residuals)
        assert fit.moving[:6].all() and fit.moving.sum() == 6
    np.testing.assert_array_equal(dirs, kept)
    np.testing.assert_array_equal(dp.ego_motion_from_scan(scan, robot, CFG, np.random.default_rng(3)).params,
                                  solver(scan, np.random.default_rng(3)).params)
    bad = MergedScan(0.0, scan.points, scan.origin, np.where(np.arange(len(scan)) == 3, 5, scan.radar),
                     scan.doppler, scan.snr)
    with pytest.raises(IndexError):
        solver(bad, rng)
    with pytest.raises(ValueError, match="directions"):        # the kernels do not check bounds: the wrappers do
        solver(scan, rng, directions=dirs[:-1])
    a = dp.ego_design(masked, lever, False)
    with pytest.raises(ValueError, match="b must be"):
        dp.robust_linear_fit(a, scan.doppler[:-1], res, res, res, CFG, rng)
    with pytest.raises(ValueError, match="levers"):
        dp.ego_design(masked, lever[:-1], False)


def test_kernel_linear_algebra_matches_numpy_for_three_unknowns_and_singular_systems():
    """The compiled fit has no LAPACK: 3 x 3 Gram matrices go through Jacobi rotations. Their smallest
    eigenvalue, inverse and the normal solve equal numpy's; rank-deficient systems give lstsq's
    minimum-norm solution (p = 1, 2, 3)."""
    from mmwave_slam.frontend.small_linalg import inverse, spread, sym_eig
    rng = np.random.default_rng(8)
    for _ in range(50):
        a = rng.normal(size=(int(rng.integers(4, 40)), 3)) * rng.uniform(0.05, 3.0, 3)
        gram = a.T @ a
        w, v = sym_eig(gram)
        np.testing.assert_allclose(np.sort(w), np.linalg.eigvalsh(gram), rtol=1e-11, atol=1e-13 * w.max())
        np.testing.assert_allclose(v @ np.diag(w) @ v.T, gram, rtol=0, atol=1e-12 * w.max())
        np.testing.assert_allclose(inverse(gram), np.linalg.inv(gram), rtol=1e-9, atol=1e-12)
    for cols in ([[1.0, 2.0, 3.0]], [[1.0, 2.0], [2.0, 4.0]], [[0.0]], [[1.0, 0.0, 1.0], [0.0, 1.0, 1.0]]):
        basis = np.array(cols, dtype=float)                      # rows span < p dimensions
        a = rng.normal(size=(12, len(basis))) @ basis
        b = rng.normal(size=12)
        x = dp.normal_solve(a, b)
        np.testing.assert_allclose(x, np.linalg.lstsq(a, b, rcond=None)[0], rtol=1e-9, atol=1e-12)
        assert spread(a.T @ a, len(a)) < 1e-6
