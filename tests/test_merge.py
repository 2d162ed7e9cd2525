"""Radar geometry and the deskewed multi-radar merger / keyframe accumulator."""

from __future__ import annotations

import numpy as np
import pytest

from mmwave_slam.backend.kinematics import WheelOdometry
from mmwave_slam.configs.robot import load_robot
from mmwave_slam.frontend.config import AccumulateConfig, MergeConfig, load_frontend_config
from mmwave_slam.frontend.geometry import robot_geometry, se2, se2_pose
from mmwave_slam.frontend.merge import Accumulator, Merger
from mmwave_slam.io.events import RadarFrame, WheelSpeeds

ROBOT = load_robot("thesis_3radar")
R = ROBOT.drive.wheel_radius
B = ROBOT.drive.wheel_base


def wheels(v: float, omega: float, t_end: float, rate: float = 50.0) -> list[WheelSpeeds]:
    """Constant body rates (m/s, rad/s) as wheel messages from t = 0."""
    wr = (v + omega * B / 2) / R
    wl = (v - omega * B / 2) / R
    return [WheelSpeeds(float(t), wl, wr) for t in np.arange(0.0, t_end, 1.0 / rate)]


def frame(t: float, sensor: str, xyz) -> RadarFrame:
    xyz = np.atleast_2d(np.asarray(xyz, dtype=float))
    return RadarFrame(t, sensor, np.column_stack([xyz, np.zeros(len(xyz)), np.full(len(xyz), 20.0)]))


def test_geometry_extrinsic_band_range_and_nan():
    geo = robot_geometry(ROBOT)["left"]
    # left radar at (0.28, 0.35, 0.52) yawed +90 deg: its x axis is base_link's y axis
    pts = np.array([[1.0, 0.0, 0.0, 0.1, 10.0],      # kept: base (0.28, 1.35, 0.52)
                    [np.nan, 0.0, 0.0, 0.0, 1.0],   # non-finite
                    [2.0, 0.0, 0.0, 0.0, 1.0],      # beyond the 1.3 m side range window
                    [1.0, 0.0, 0.5, 0.0, 1.0]])     # z = 1.02 m, above the 0.8 m band
    xyz, cols, counts = geo.apply(pts)
    np.testing.assert_allclose(xyz, [[0.28 - 0.35 * 0 + 0.0008, 1.35, 0.52]], atol=2e-3)
    np.testing.assert_allclose(cols, [[0.1, 10.0]])
    assert counts == {"non_finite": 1, "range": 1, "height": 1}


def test_merge_keeps_radar_origin_and_counts():
    odo = WheelOdometry.from_robot(ROBOT)
    merger = Merger(ROBOT, MergeConfig(period=0.1, deskew=True), odo)
    events = [*wheels(0.0, 0.0, 1.0)]
    events += [frame(0.02, "front", [1.0, 0.0, 0.0]), frame(0.05, "left", [[0.5, 0.0, 0.0], [0.6, 0.1, 0.0]]),
               frame(0.31, "front", [1.0, 0.0, 0.0]), frame(0.33, "ghost", [1.0, 0.0, 0.0])]
    events.sort(key=lambda e: e.t)
    scans = list(merger.process(events))
    first = scans[0]
    assert len(first) == 3 and first.t == pytest.approx(0.1)
    np.testing.assert_allclose(first.origin[0], [0.68, 0.0, 0.52], atol=1e-9)      # front radar
    np.testing.assert_allclose(first.origin[1:, 1], 0.35, atol=1e-9)              # left radar
    assert list(first.radar) == [0, 1, 1]
    assert merger.stats.frames_dropped["unknown_sensor"] == 1
    assert merger.stats.silent_scans["right"] == len(scans)                       # never heard from
    assert merger.stats.empty_scans >= 1                                          # 0.2-0.3 s had nothing


def test_late_frame_dropped_and_counted():
    odo = WheelOdometry.from_robot(ROBOT)
    merger = Merger(ROBOT, MergeConfig(period=0.1), odo)
    for w in wheels(0.0, 0.0, 1.0):
        odo.add(w)
    merger.add(frame(0.05, "front", [1.0, 0.0, 0.0]))
    merger.add(frame(0.25, "front", [1.0, 0.0, 0.0]))
    out = merger.add(frame(0.12, "front", [1.0, 0.0, 0.0]))   # older than the open period 0.2-0.3 s
    assert out == [] and merger.stats.frames_dropped["late"] == 1


@pytest.mark.parametrize("deskew", [True, False])
def test_deskew_moves_points_to_merge_time(deskew):
    """Turning in place at 1 rad/s: a wall point seen 0.08 s before the merge time must appear
    rotated by -0.08 rad in base_link at the merge time (only with deskew)."""
    omega = 1.0
    odo = WheelOdometry.from_robot(ROBOT)
    merger = Merger(ROBOT, MergeConfig(period=0.1, deskew=deskew), odo)
    events = sorted([*wheels(0.0, omega, 1.0), frame(0.12, "front", [2.0, 0.0, 0.0]),
                     frame(0.35, "front", [2.0, 0.0, 0.0])], key=lambda e: e.t)
    scans = [s for s in merger.process(events) if len(s)]
    scan = scans[0]
    assert scan.t == pytest.approx(0.2)
    p = scan.points[0]
    angle = np.arctan2(p[1], p[0])
    expected = se2_pose(np.linalg.inv(se2(odo.pose(0.2))) @ se2(odo.pose(0.12)))
    if deskew:
        assert expected[2] == pytest.approx(-0.08, abs=2e-3)
        np.testing.assert_allclose(p[:2], (se2(expected) @ [2.68, 0.0, 1.0])[:2], atol=1e-9)
        assert angle < -0.06
    else:
        assert angle == pytest.approx(0.0, abs=1e-12)


def test_accumulator_closes_on_count_and_expresses_in_last_frame():
    odo = WheelOdometry.from_robot(ROBOT)
    for w in wheels(1.0, 0.0, 2.0):   # 1 m/s straight
        odo.add(w)
    merger = Merger(ROBOT, MergeConfig(period=0.1), odo)
    acc = Accumulator(AccumulateConfig(scans=3, max_distance=10, max_rotation=3, max_time=10), odo)
    keys = []
    for t in (0.05, 0.15, 0.25, 0.35):
        for s in merger.add(frame(t, "front", [2.0, 0.0, 0.0])):
            k = acc.add(s)
            if k is not None:
                keys.append(k)
    assert len(keys) == 1
    key = keys[0]
    assert key.t == pytest.approx(0.35) and len(key) == 3   # periods start at the first event, 0.05 s
    # a point 2.68 m ahead of base_link at each frame time (0.05, 0.15, 0.25 s), seen from the
    # pose at 0.35 s after driving (0.35 - t) m at 1 m/s
    np.testing.assert_allclose(key.points[:, 0], 2.68 - (0.35 - np.array([0.05, 0.15, 0.25])), atol=1e-6)
    # the oldest origin is 0.2 m behind the newest
    assert key.origin[0, 0] == pytest.approx(key.origin[-1, 0] - 0.2, abs=1e-6)


def test_simulated_merge_runs_clean():
    pytest.importorskip("mmwave_slam.sim.world")
    from mmwave_slam.sim.simulator import simulate
    from mmwave_slam.sim.world import load_world

    run = simulate(load_world("thesis_corridor"), ROBOT, 5.0, seed=3)
    cfg = load_frontend_config()
    merger = Merger(ROBOT, cfg.merge, WheelOdometry.from_robot(ROBOT))
    scans = list(merger.process(run.events))
    assert len(scans) == pytest.approx(50, abs=1)
    st = merger.stats
    assert st.points_kept == sum(len(s) for s in scans)
    assert st.points_in == st.points_kept + sum(st.points_dropped.values())
    assert all(v > 0 for v in st.frames.values()) and sum(st.frames_dropped.values()) == 0
    assert np.mean([len(s) for s in scans]) > 20


def test_apply_frames_equals_per_frame_apply_and_deskew():
    """The batched transform of several frames = each frame's RadarGeometry.apply, then its planar
    move (points to 1e-12 m, same columns, frame index and summed drop counts)."""
    from mmwave_slam.frontend.geometry import apply_frames, robot_geometry, se2, transform_xy
    geos = list(robot_geometry(load_robot("thesis_3radar")).values())
    rng = np.random.default_rng(2)
    frames = [np.column_stack([rng.uniform(-6, 6, (n, 2)), rng.uniform(-0.5, 0.5, n), rng.normal(size=n),
                               rng.uniform(5, 30, n)]) for n in (40, 0, 25)]
    frames[0][3, 0] = np.nan
    moves = np.array([se2(rng.normal(0, 0.1, 3)) for _ in frames])
    xyz, cols, of, counts = apply_frames(geos, frames, moves)
    total = {"non_finite": 0, "range": 0, "height": 0}
    for k, (g, f) in enumerate(zip(geos, frames)):   # reference: the extrinsic and gates written out
        base = f[:, :3] @ g.extrinsic[:3, :3].T + g.extrinsic[:3, 3]
        finite = np.isfinite(f[:, :4]).all(axis=1)
        rng_ok = (np.hypot(f[:, 0], f[:, 1]) >= g.range_window[0]) & (np.hypot(f[:, 0], f[:, 1]) <= g.range_window[1])
        with np.errstate(invalid="ignore"):
            band = (base[:, 2] >= g.height_band[0]) & (base[:, 2] <= g.height_band[1])
        keep = finite & rng_ok & band
        np.testing.assert_allclose(xyz[of == k], transform_xy(moves[k], base[keep]), atol=1e-12)
        np.testing.assert_array_equal(cols[of == k], f[keep][:, [3, 4]])
        total["non_finite"] += int((~finite).sum())
        total["range"] += int((finite & ~rng_ok).sum())
        total["height"] += int((finite & rng_ok & ~band).sum())
    assert counts == total and counts["non_finite"] == 1 and counts["range"] > 0



def test_deskewed_turning_scans_land_on_true_walls_and_stamps_are_sampling_times():
    """lab_room, one radar, in-place turns at ~1.3 rad/s: with deskew the merged points, placed with the
    true pose at the scan's stamp, lie on the true walls (2.3 cm mean, the radar's own noise), well below
    the undeskewed 3.8 cm; and the simulated frames are sampled at their stamps: the merge believing
    them 30 ms early or late (a half-period-style timing slip) is clearly worse (~3.3 cm)."""
    from mmwave_slam.eval.odometry_drift import deskew_benefit
    from mmwave_slam.sim.simulator import simulate
    from mmwave_slam.sim.world import load_world

    robot, world = load_robot("turtlebot3_1radar"), load_world("lab_room")
    run = simulate(world, robot, 120.0, seed=1)
    cfg = load_frontend_config()
    base = deskew_benefit(run, world, robot, cfg, min_yaw_rate=0.8)
    assert base["scans"] >= 20
    assert base["deskew_mean"] < 0.03 and base["deskew_mean"] < 0.75 * base["raw_mean"]
    for shift in (-0.03, 0.03):
        moved = deskew_benefit(run, world, robot, cfg, min_yaw_rate=0.8, stamp_shift=shift)
        assert moved["deskew_mean"] > 1.15 * base["deskew_mean"]


def test_true_poses_oracle_and_icp_turns_modes():
    """The oracle pose source answers with the ground truth and still feeds the wheel odometry;
    ``icp_turns`` refuses an unknown mode."""
    from mmwave_slam.eval.odometry_drift import TruePoses, ground_truth_at, icp_turns
    from mmwave_slam.sim.simulator import simulate
    from mmwave_slam.sim.world import load_world

    robot = load_robot("turtlebot3_1radar")
    run = simulate(load_world("lab_room"), robot, 3.0, seed=1)
    odo = WheelOdometry.from_robot(robot)
    oracle = TruePoses(run, odo)
    fed = sum(oracle.add(e) for e in run.events if isinstance(e, WheelSpeeds))
    assert fed == len(odo) > 50
    np.testing.assert_allclose(oracle.pose(1.234), ground_truth_at(run, np.array([1.234]))[0])
    with pytest.raises(ValueError, match="mode"):
        icp_turns(run, robot, load_frontend_config(), "sideways")


def test_apply_frames_keeps_nan_snr_handles_empty_and_checks_lengths():
    from mmwave_slam.frontend.geometry import apply_frames

    geos = list(robot_geometry(ROBOT).values())
    pts = np.array([[1.0, 0.0, 0.0, 0.2, np.nan], [1.0, 0.0, 0.0, np.nan, 3.0]])
    xyz, cols, of, counts = apply_frames(geos[:1], [pts], np.eye(3)[None])
    assert len(xyz) == 1 and np.isnan(cols[0, 1]) and cols[0, 0] == 0.2 and counts["non_finite"] == 1
    xyz, cols, of, counts = apply_frames([], [], np.zeros((0, 3, 3)))
    assert xyz.shape == (0, 3) and cols.shape == (0, 2) and of.shape == (0,) and sum(counts.values()) == 0
    with pytest.raises(ValueError, match="one of each per frame"):
        apply_frames(geos[:2], [pts], np.eye(3)[None])


def test_transform_xy_blocks_equals_transform_xy_per_block():
    from mmwave_slam.frontend.geometry import transform_xy, transform_xy_blocks

    rng = np.random.default_rng(6)
    mats = np.array([se2(rng.normal(0, 1, 3)) for _ in range(4)])
    sizes = np.array([3, 0, 5, 2])
    pts = rng.normal(size=(10, 3))
    out = transform_xy_blocks(mats, sizes, pts)
    ref = np.vstack([transform_xy(m, b) for m, b in zip(mats, np.split(pts, np.cumsum(sizes)[:-1]))])
    np.testing.assert_allclose(out, ref, atol=1e-15)
    np.testing.assert_array_equal(out[:, 2], pts[:, 2])
    with pytest.raises(ValueError, match="blocks"):
        transform_xy_blocks(mats, [3, 0, 5, 1], pts)


def test_transform_frames_gives_ray_origins_and_radar_rows():
    """transform_frames on per-radar tables: each kept point carries its radar's row and the radar
    position moved like the points; rows outside the tables are refused."""
    from mmwave_slam.frontend.geometry import apply_frames, stack_geometries, transform_frames

    geos = sorted(robot_geometry(ROBOT).values(), key=lambda g: g.index)
    ext, gates = stack_geometries(geos)
    rng = np.random.default_rng(1)
    frames = [np.column_stack([rng.uniform(0.3, 1.2, (n, 2)), rng.uniform(-0.1, 0.1, n), rng.normal(size=n),
                               rng.uniform(5, 30, n)]) for n in (30, 20)]
    moves = np.array([se2(rng.normal(0, 0.1, 3)) for _ in frames])
    radar = [2, 0]
    xyz, origin, rows, dop, snr, counts = transform_frames(ext, gates, radar, frames, moves)
    ref_xyz, ref_cols, of, ref_counts = apply_frames([geos[2], geos[0]], frames, moves)
    np.testing.assert_array_equal(xyz, ref_xyz)
    np.testing.assert_array_equal(np.column_stack([dop, snr]), ref_cols)
    np.testing.assert_array_equal(rows, np.array(radar)[of])
    assert counts == ref_counts and len(xyz) > 10
    for f, r in enumerate(radar):
        moved = moves[f] @ np.r_[geos[r].origin[:2], 1.0]
        np.testing.assert_allclose(origin[of == f], np.tile([*moved[:2], geos[r].origin[2]], ((of == f).sum(), 1)),
                                   atol=1e-15)
    with pytest.raises(ValueError, match="outside"):
        transform_frames(ext, gates, [3, 0], frames, moves)
