"""ICP odometry: registration, degeneracy-aware covariance, failure reasons, drift on the simulator."""

from __future__ import annotations

import numpy as np
import pytest

from mmwave_slam.frontend.config import IcpConfig, load_frontend_config
from mmwave_slam.frontend.geometry import se2, transform_xy
from mmwave_slam.frontend.icp import IcpOdometry
from mmwave_slam.frontend.scan import MergedScan

CFG = load_frontend_config().icp


def wall_points(segments, step: float, noise: float, rng: np.random.Generator) -> np.ndarray:
    """Points (N,2) every ``step`` m along segments ((x0, y0, x1, y1), map frame) plus noise."""
    out = []
    for x0, y0, x1, y1 in segments:
        n = int(np.hypot(x1 - x0, y1 - y0) / step)
        f = rng.uniform(0, 1, n)
        out.append(np.column_stack([x0 + f * (x1 - x0), y0 + f * (y1 - y0)]))
    pts = np.vstack(out)
    return pts + rng.normal(0, noise, pts.shape)


def scan_at(world_xy: np.ndarray, pose, t: float) -> MergedScan:
    """The map-frame points seen from ``pose`` (x, y, yaw) as a scan in base_link."""
    local = transform_xy(np.linalg.inv(se2(pose)), world_xy)
    n = len(local)
    pts = np.column_stack([local, np.full(n, 0.3)])
    return MergedScan(t, pts, np.zeros((n, 3)), np.zeros(n, dtype=int), np.zeros(n), np.zeros(n))


CORRIDOR = [(-5, -0.75, 5, -0.75), (-5, 0.75, 5, 0.75)]
CORNER = [(-5, -0.75, 0.75, -0.75), (0.75, -0.75, 0.75, 5), (-5, 0.75, -0.75, 0.75), (-0.75, 0.75, -0.75, 5)]


def two_step(segments, true_delta, wheel_delta, seed: int = 0, config: IcpConfig = CFG):
    rng = np.random.default_rng(seed)
    icp = IcpOdometry(config)
    assert icp.register(scan_at(wall_points(segments, 0.02, 0.01, rng), (0, 0, 0), 0.0), np.zeros(3),
                        np.zeros((3, 3))) is None
    wheel_cov = np.diag([0.02, 0.02, 0.01]) ** 2
    return icp.register(scan_at(wall_points(segments, 0.02, 0.01, rng), true_delta, 0.5), wheel_delta, wheel_cov)


def test_corner_registers_and_is_well_constrained():
    true = np.array([0.20, 0.05, 0.05])
    step = two_step(CORNER, true, true + [0.05, -0.04, 0.02])
    assert step.ok, step.reason
    assert np.all(np.abs(step.delta - true) < [0.02, 0.02, 0.01]), step.delta
    sig = np.sqrt(np.diag(step.covariance))
    assert sig[0] < 0.03 and sig[1] < 0.03 and sig[2] < 0.02
    assert step.inlier_ratio > 0.8


def test_corridor_is_degenerate_along_its_axis():
    true = np.array([0.20, 0.05, 0.02])
    corridor = two_step(CORRIDOR, true, true + [0.03, 0.0, 0.0])
    corner = two_step(CORNER, true, true + [0.03, 0.0, 0.0])
    assert corridor.ok and corner.ok
    var_c, var_k = np.diag(corridor.covariance), np.diag(corner.covariance)
    # across the corridor (y) and in yaw it is as good as the corner; along it far worse
    assert var_c[0] > 30 * var_c[1]
    assert var_c[0] > 30 * var_k[0]
    assert var_c[1] < 3 * var_k[1]
    # across the corridor the measurement is right
    assert corridor.delta[1] == pytest.approx(true[1], abs=0.02)
    # the fused increment takes the along-corridor motion from the wheels
    assert corridor.fused[0] == pytest.approx(corridor.wheel_delta[0], abs=0.01)


def test_too_few_points_falls_back_to_wheels():
    icp = IcpOdometry(CFG)
    rng = np.random.default_rng(1)
    icp.register(scan_at(wall_points(CORNER, 0.05, 0.01, rng), (0, 0, 0), 0.0), np.zeros(3), np.zeros((3, 3)))
    few = scan_at(np.array([[1.0, 0.75], [2.0, 0.75]]), (0, 0, 0), 0.5)
    wd = np.array([0.1, 0.0, 0.0])
    step = icp.register(few, wd, np.eye(3) * 1e-4)
    assert not step.ok and step.reason == "too_few_points"
    np.testing.assert_allclose(step.fused, wd)
    np.testing.assert_allclose(icp.pose, wd)
    assert icp.counts["too_few_points"] == 1


def test_wheel_disagreement_is_reported():
    true = np.array([0.20, 0.0, 0.0])
    step = two_step(CORNER, true, true + [0.0, 0.0, 0.12])    # wheel yaw 0.12 rad off (slip in a turn)
    assert not step.ok and step.reason == "wheel_disagreement"
    assert step.mahalanobis2 > CFG.gate_chi2


def test_doppler_disagreement_is_reported():
    rng = np.random.default_rng(2)
    icp = IcpOdometry(CFG)
    icp.register(scan_at(wall_points(CORNER, 0.02, 0.01, rng), (0, 0, 0), 0.0), np.zeros(3), np.zeros((3, 3)))
    true = np.array([0.2, 0.0, 0.0])
    step = icp.register(scan_at(wall_points(CORNER, 0.02, 0.01, rng), true, 0.5), true, np.eye(3) * 1e-4,
                        doppler=(np.array([-0.3, 0.0, 0.0]), np.eye(3) * 1e-4))
    assert not step.ok and step.reason == "doppler_disagreement"


def test_poor_overlap_is_reported():
    rng = np.random.default_rng(3)
    icp = IcpOdometry(CFG)
    icp.register(scan_at(wall_points(CORRIDOR, 0.02, 0.01, rng), (0, 0, 0), 0.0), np.zeros(3), np.zeros((3, 3)))
    elsewhere = wall_points([(-5, 3.0, 5, 3.0), (-5, 4.5, 5, 4.5)], 0.02, 0.01, rng)   # nothing near the map
    step = icp.register(scan_at(elsewhere, (0, 0, 0), 0.5), np.zeros(3), np.eye(3) * 1e-4)
    assert not step.ok and step.reason == "poor_overlap"


def _corridor_report(duration: float):
    from mmwave_slam.configs.robot import load_robot
    from mmwave_slam.eval.odometry_drift import odometry_drift
    from mmwave_slam.sim.simulator import simulate
    from mmwave_slam.sim.world import load_world

    robot = load_robot("thesis_3radar")
    run = simulate(load_world("thesis_corridor"), robot, duration, seed=1, route="corridor")
    return odometry_drift(run, robot, load_frontend_config())


def test_short_simulated_run_stays_registered():
    """30 s down the corridor: ICP keeps registering and stays within a few decimetres of the truth.
    (Over 30 s of straight corridor wheels are as good; ICP pays off in the turn, see the slow test.)"""
    report = _corridor_report(30.0)
    assert report.wheel.path_length > 12.0
    assert report.icp_counts["accepted"] > 0.9 * (report.keyframes - 1)
    assert report.icp.max_error < 0.35
    assert report.icp.final_heading_error < np.radians(2.0)


@pytest.mark.slow
def test_corridor_there_and_back_icp_drift_a_third_of_wheels():
    """130 s down the corridor and back (docs/frontend.md): ICP + wheel prior drift <= 1/3 of wheels."""
    report = _corridor_report(130.0)
    assert report.wheel.path_length > 40.0
    assert report.icp.drift_per_metre < report.wheel.drift_per_metre / 3
    assert report.icp.max_error < report.wheel.max_error / 3


def test_closed_form_line_normals_match_eigh():
    """line_normals' closed-form 2 x 2 eigen-decomposition against numpy.linalg.eigh of the same
    neighbourhood scatter: normals equal up to sign, linearity to 1e-9; isolated points get 0."""
    from scipy.spatial import cKDTree

    from mmwave_slam.frontend.icp import line_normals

    rng = np.random.default_rng(4)
    t = rng.uniform(-2, 2, 300)
    ang = rng.uniform(0, np.pi, 6)
    pts = np.vstack([np.column_stack([np.cos(a) * t[50 * i:50 * i + 50] + i, np.sin(a) * t[50 * i:50 * i + 50]])
                     for i, a in enumerate(ang)] + [rng.uniform(-3, 9, (40, 2)), [[30.0, 30.0]]])
    pts[:300] += rng.normal(0, 0.01, (300, 2))
    tree = cKDTree(pts)
    normals, lin = line_normals(pts, tree, pts, 10, 0.5)
    dist, idx = tree.query(pts, k=10, distance_upper_bound=0.5)
    for m in range(len(pts)):
        near = pts[idx[m][np.isfinite(dist[m])]]
        if len(near) < 3:
            assert lin[m] == 0.0
            continue
        w, v = np.linalg.eigh(np.cov(near.T, bias=True))
        assert abs(abs(normals[m] @ v[:, 0]) - 1.0) < 1e-9
        assert lin[m] == pytest.approx(1.0 - w[0] / w[1], abs=1e-9)
    assert np.allclose(np.hypot(normals[:, 0], normals[:, 1]), 1.0)


def test_map_pose_places_the_scan_and_starts_the_next_step():
    """``register(map_pose=...)`` (the measurement oracle): the scan enters the map at that pose and the
    next step's increment is measured from it; without it the fused pose is used."""
    rng = np.random.default_rng(5)
    world = wall_points(CORNER, 0.02, 0.01, rng)
    wheel_cov = np.diag([0.02, 0.02, 0.01]) ** 2
    icp = IcpOdometry(CFG)
    icp.register(scan_at(world, (0, 0, 0), 0.0), np.zeros(3), np.zeros((3, 3)))
    true1, true2 = np.array([0.2, 0.0, 0.05]), np.array([0.4, 0.02, 0.10])
    wrong = true1 + [0.0, 0.0, 0.03]        # biased wheels: the fused pose would carry part of it
    step1 = icp.register(scan_at(world, true1, 0.5), wrong, wheel_cov, map_pose=true1)
    assert step1.ok and abs(step1.delta[2] - true1[2]) < 0.01
    np.testing.assert_allclose(icp.pose, true1)
    step2 = icp.register(scan_at(world, true2, 1.0), wrong, wheel_cov)
    assert step2.ok
    # measured from true1 (not from the fused pose of step 1): the true increment true1 -> true2
    from mmwave_slam.frontend.geometry import relative_pose
    assert np.all(np.abs(step2.delta - relative_pose(true1, true2)) < [0.02, 0.02, 0.01]), step2.delta
    assert not np.allclose(icp.pose, true2, atol=1e-9)     # no map_pose: the fused pose


def test_map_partners_equal_the_kd_tree_reference():
    """_MapLines.partners (one compiled pass: transform, nearest partner in the PlanarGrid, line fit at
    first use) gives bit for bit what scipy's cKDTree and line_normals give: same partners, same
    on-line mask, same normals; each partner is fitted once."""
    from scipy.spatial import cKDTree

    from mmwave_slam.frontend.icp import _MapLines, line_normals
    from mmwave_slam.frontend.planar_grid import PlanarGrid

    rng = np.random.default_rng(9)
    map_xy = wall_points(CORNER, 0.01, 0.01, rng)
    map_xy = np.vstack([map_xy, rng.uniform(-5, 5, (200, 2))])             # clutter off the walls
    source = wall_points(CORNER, 0.05, 0.02, rng)[::3] + [0.03, -0.02]
    pose = np.array([0.05, -0.03, 0.02])
    lines = _MapLines(map_xy, PlanarGrid(map_xy, CFG.voxel_size), 15, 0.3, 0.7)
    world, idx, use = lines.partners(source, pose, 0.5)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    np.testing.assert_allclose(world, source @ np.array([[c, s], [-s, c]]) + pose[:2], rtol=0, atol=1e-15)
    tree = cKDTree(map_xy)
    _, ref_idx = tree.query(world, distance_upper_bound=0.5)
    np.testing.assert_array_equal(idx, ref_idx)
    found = idx < len(map_xy)
    assert found.sum() > 0.9 * len(source)
    normals, lin = line_normals(map_xy, tree, map_xy[idx[found]], 15, 0.3)
    np.testing.assert_array_equal(use[found], lin >= 0.7)
    assert not use[~found].any()
    np.testing.assert_array_equal(lines.normals[idx[found]], normals)
    assert lines.fitted == len(np.unique(idx[found]))
    lines.partners(source, pose, 0.5)                                      # cached: no new fits
    assert lines.fitted == len(np.unique(idx[found]))


def test_point_to_line_system_matches_the_numpy_form():
    """The compiled point-to-line normal equations (weighted and not) against J^T W J / J^T W r written
    out with numpy; the covariance is their inverse with the variance floor and caps."""
    from mmwave_slam.frontend.icp import _line_system, point_to_line_covariance

    rng = np.random.default_rng(8)
    world, part = rng.uniform(-3, 3, (50, 2)), rng.uniform(-3, 3, (50, 2))
    ang = rng.uniform(0, np.pi, 50)
    normals = np.column_stack([np.cos(ang), np.sin(ang)])
    pose = np.array([0.4, -0.2, 0.3])
    lever = world - pose[:2]
    jac = np.column_stack([normals, -normals[:, 0] * lever[:, 1] + normals[:, 1] * lever[:, 0]])
    resid = np.einsum("nd,nd->n", normals, world - part)
    for scale in (0.0, 0.1):
        w = np.ones(50) if scale == 0 else (scale ** 2 / (scale ** 2 + resid ** 2)) ** 2
        h, g, rr = _line_system(world, part, normals, pose[0], pose[1], scale)
        np.testing.assert_allclose(h, jac.T @ (w[:, None] * jac), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(g, jac.T @ (w * resid), rtol=1e-12, atol=1e-12)
        assert rr == pytest.approx(resid @ resid, rel=1e-12)
    cap = np.array([1.0, 1.0, 0.1])
    sigma2 = max(0.15 ** 2, resid @ resid / 47)
    expected = np.linalg.inv(jac.T @ jac / sigma2 + np.diag(1 / cap))
    np.testing.assert_allclose(point_to_line_covariance(world, part, normals, pose, 0.15, cap), expected, rtol=1e-10)
    empty = point_to_line_covariance(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)), pose, 0.15, cap)
    np.testing.assert_allclose(empty, np.diag(cap))


def test_planar_points_drop_moving_non_finite_and_far():
    from mmwave_slam.frontend.icp import _planar_points

    pts = np.array([[1.0, 0.0, 0.3], [2.0, 2.0, 0.5], [np.nan, 0.0, 0.0], [0.0, 1.0, np.inf],
                    [5.0, 4.0, 0.0], [0.5, 0.5, 0.1]])
    moving = np.array([False, False, False, False, False, True])
    np.testing.assert_array_equal(_planar_points(pts, moving, 6.0), [[1.0, 0.0, 0.0], [2.0, 2.0, 0.0]])
    assert _planar_points(np.zeros((0, 3)), np.zeros(0, dtype=bool), 6.0).shape == (0, 3)


def test_scalar_pose_algebra_matches_the_batched_forms():
    """compose (scalar math) = compose_increments + wrap; relative_pose's single-pose path = its batch path."""
    from mmwave_slam.frontend.geometry import compose_increments, relative_pose, wrap_angle
    from mmwave_slam.frontend.icp import compose

    rng = np.random.default_rng(3)
    a, b = rng.uniform(-4, 4, (20, 3)), rng.uniform(-4, 4, (20, 3))
    for p, d in zip(a, b):
        ref = compose_increments(d[None], p)[-1]
        ref[2] = wrap_angle(ref[2])
        np.testing.assert_array_equal(compose(p, d), ref)
    batch = relative_pose(a, b)
    for k in range(20):
        np.testing.assert_array_equal(relative_pose(a[k], b[k]), batch[k])
