"""SlamPipeline: bad input is counted not raised, odometry from poses, step composition, listeners,
and the slam.yaml section check."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mmwave_slam.backend.candidates import (Candidate, PoseOdometry, PoseOdometryConfig, chain_steps, compose_with_covariance,
                                            laser_to_scan)
from mmwave_slam.backend.kinematics import compose_increments
from mmwave_slam.backend.pipeline import SlamPipeline
from mmwave_slam.configs import ConfigError
from mmwave_slam.configs.robot import load_robot
from mmwave_slam.eval.slam_config import load_slam_config
from mmwave_slam.frontend.scan import MergedScan
from mmwave_slam.io.events import LaserScan, OdometryPose, RadarFrame, WheelSpeeds


def test_compose_with_covariance_matches_monte_carlo():
    rng = np.random.default_rng(3)
    d1, d2 = np.array([1.0, 0.2, 0.7]), np.array([0.5, -0.1, -0.3])
    c1, c2 = np.diag([1e-4, 4e-4, 1e-4]), np.diag([9e-4, 1e-4, 4e-4])
    mean, cov = compose_with_covariance(d1, c1, d2, c2)
    a = d1 + rng.multivariate_normal(np.zeros(3), c1, 20000)
    b = d2 + rng.multivariate_normal(np.zeros(3), c2, 20000)
    samples = np.array([compose_increments(bb[None, :], aa)[-1] for aa, bb in zip(a, b)])
    np.testing.assert_allclose(mean, compose_increments(d2[None, :], d1)[-1], atol=1e-12)
    np.testing.assert_allclose(np.cov(samples.T), cov, rtol=0.1, atol=2e-5)


def test_pose_odometry_interpolates_and_counts_bad_poses():
    odo = PoseOdometry()
    assert odo.add(OdometryPose(0.0, 0.0, 0.0, 3.1))
    assert odo.add(OdometryPose(1.0, 1.0, 0.0, -3.1))          # crosses +-pi: unwrapped
    assert not odo.add(OdometryPose(0.5, 9.0, 9.0, 0.0))        # not after the previous
    assert not odo.add(OdometryPose(2.0, np.nan, 0.0, 0.0))
    assert odo.dropped == {"not_after_previous": 1, "non_finite": 1}
    np.testing.assert_allclose(odo.pose(0.5), [0.5, 0.0, 3.1 + (2 * np.pi - 6.2) / 2], atol=1e-12)
    delta, cov = odo.increment_with_covariance(0.0, 1.0)
    np.testing.assert_allclose(delta[:2], [np.cos(3.1), -np.sin(3.1)], atol=1e-9)   # +x seen heading ~pi
    assert cov[0, 0] == pytest.approx(odo.config.translation_variance * 1.0 + odo.config.floor_variance)
    with pytest.raises(ValueError):
        odo.pose(5.0)


def test_pose_odometry_rotation_in_place_has_translation_noise():
    """A rotation in place gets translation_per_radian x |turn| of translation variance (the term whose
    absence left a 1.4 mm sigma and an indeterminate iSAM2 system on Intel-as-radar)."""
    cfg = PoseOdometryConfig(translation_per_radian=0.01)
    odo = PoseOdometry(cfg)
    assert odo.add(OdometryPose(0.0, 2.0, 1.0, 0.0)) and odo.add(OdometryPose(1.0, 2.0, 1.0, 0.5))
    _, cov = odo.increment_with_covariance(0.0, 1.0)
    assert cov[0, 0] == pytest.approx(0.01 * 0.5 + cfg.floor_variance, rel=1e-9)
    assert cov[2, 2] == pytest.approx(cfg.rotation_variance * 0.5 + cfg.floor_variance, rel=1e-9)
    assert PoseOdometryConfig().translation_per_radian == 0.0


def _cand(i, wd, icp=None):
    return Candidate(i, float(i), np.zeros(3), MergedScan.empty(float(i)), np.asarray(wd, float),
                     np.eye(3) * 1e-3, icp)


def test_chain_steps_composes_wheel_increments():
    c = [Candidate(0, 0.0, np.zeros(3), MergedScan.empty(0.0)), _cand(1, [1.0, 0, np.pi / 2]), _cand(2, [1.0, 0, 0])]
    wd, wc, icp = chain_steps(c)
    np.testing.assert_allclose(wd, [1.0, 1.0, np.pi / 2], atol=1e-12)
    assert icp is None and wc[1, 1] > wc[0, 0] * 0.5


def test_laser_to_scan_uses_mount_and_window():
    mount = np.eye(4)
    mount[0, 3] = 0.2
    scan = LaserScan(1.0, "laser", -np.pi / 2, np.pi / 2, np.array([1.0, 2.0, np.inf]))
    out = laser_to_scan(scan, mount, (0.5, 1.5))
    np.testing.assert_allclose(out.points, [[0.2, -1.0, 0.0]], atol=1e-12)
    assert (out.radar == -1).all() and out.origin[0, 0] == 0.2


def test_bad_events_are_counted_never_raised():
    robot = load_robot("thesis_3radar")
    pipe = SlamPipeline(robot, load_slam_config(), np.random.default_rng(0))
    good = np.zeros((3, 5))
    good[:, 0] = [1.0, 2.0, 3.0]
    events = [WheelSpeeds(0.0, 1.0, 1.0), WheelSpeeds(float("nan"), 1.0, 1.0),
              RadarFrame(0.05, "no_such_radar", good), LaserScan(0.06, "laser", 0.0, 0.1, np.ones(3)),
              WheelSpeeds(0.1, 1.0, 1.0), WheelSpeeds(0.08, 1.0, 1.0),     # out of order
              OdometryPose(0.11, 0.0, 0.0, 0.0), RadarFrame(0.12, robot.radars[0].name, good)]
    for e in events:
        assert pipe.process(e) == []
    dropped = pipe.dropped()
    assert dropped["event_non_finite_time"] == 1
    assert dropped["event_out_of_order"] == 1
    assert dropped["radar_frame_unknown_sensor"] == 1
    assert dropped["laser_scan_not_used"] == 1
    assert pipe.frontend.counts["unused_OdometryPose"] == 1
    assert len(pipe.finish()) == 1 and pipe.errors == []     # the one good radar frame: one keyframe


def test_pipeline_on_poses_drives_keyframes_and_listeners():
    """A CARMEN-like robot (laser, odometry poses) in a square room: keyframes, listeners, pose."""
    robot = load_robot("carmen_lidar")
    cfg = load_slam_config()
    pipe = SlamPipeline(robot, cfg, np.random.default_rng(0))
    got, moved = [], []
    pipe.on_keyframe.append(got.append)
    pipe.on_poses_changed.append(moved.append)
    angles = -np.pi / 2 + np.arange(181) * np.pi / 180
    for k in range(100):
        t, x = 0.1 * k, 0.03 * k                                   # 0.3 m/s along x in a 6 x 4 m room
        pipe.process(OdometryPose(t, x, 0.0, 0.0))
        c, s = np.cos(angles), np.sin(angles)
        with np.errstate(divide="ignore"):
            r = np.minimum(np.where(c > 0, (3.0 - x) / c, np.inf), np.where(s > 0, 2.0 / s, np.where(s < 0, -2.0 / s, np.inf)))
        pipe.process(LaserScan(t + 0.01, "laser", -np.pi / 2, np.pi / 180, r))
    poses = pipe.finish()
    assert len(got) == len(poses) >= 10
    assert moved and moved[-1] is poses
    last = max(poses)
    assert abs(poses[last][0] - got[-1].t * 0.3) < 0.05        # ICP + odometry agree with the true motion
    assert pipe.pose is not None and abs(pipe.pose[1]) < 0.05
    lat = pipe.latency()
    assert set(lat) >= {"merge", "doppler", "upsample", "icp", "graph", "loop", "total"}
    assert lat["total"]["frames"] == 100


def test_unknown_slam_section_is_a_config_error(tmp_path):
    bad = tmp_path / "slam.yaml"
    bad.write_text("frontend: {}\nbackedn: {}\n")
    with pytest.raises(ConfigError, match=r"backedn.*allowed: frontend, backend, mapping, pipeline"):
        load_slam_config(bad)
    bad.write_text("pipeline: {redraw_every: 0}\n")
    with pytest.raises(ConfigError, match="redraw_every"):
        load_slam_config(bad)
    bad.write_text("backend: {loop_closure: {gate: 3}}\n")
    with pytest.raises(ConfigError, match=str(bad)):
        load_slam_config(bad)


def test_keyframe_worker_gives_the_same_outputs_as_the_synchronous_run(tmp_path):
    """40 s corridor: graph update + loop search on the worker thread, joined when the next (lag 1)
    or the third (lag 3, the default) keyframe after is added, write the same trajectory and graph
    bytes as the synchronous run (lag 0); the loop search is then off the frame path. The pose
    listeners get the same notifications (count and poses) at every lag."""
    from mmwave_slam.eval.run import run_log
    from mmwave_slam.io.bags import write_bag
    from mmwave_slam.sim.simulator import simulate
    from mmwave_slam.sim.world import load_world

    robot, world = load_robot("thesis_3radar"), load_world("thesis_corridor")
    sim = simulate(world, robot, 40.0, seed=1)
    bag = tmp_path / "corr40.mcap"
    write_bag(bag, sim.events, robot, {"world": world.name, "seed": 1, "duration_s": 40.0})
    assert load_slam_config().pipeline.keyframe_lag == 3
    metrics, notified = {}, {}
    from mmwave_slam.backend import pipeline as pl
    original = pl.SlamPipeline._notify_poses
    for lag in (0, 1, 3):
        cfg = load_slam_config()
        cfg = dataclasses.replace(cfg, pipeline=cfg.pipeline.model_copy(
            update={"keyframe_lag": lag, "keyframe_worker": "thread"}))
        seen = notified[lag] = []
        pl.SlamPipeline._notify_poses = lambda self, poses, seen=seen: (seen.append(dict(poses)), original(self, poses))
        try:
            metrics[lag] = run_log(bag, tmp_path / str(lag), config=cfg, progress=False)
        finally:
            pl.SlamPipeline._notify_poses = original
    assert len(notified[0]) > 5
    for lag in (1, 3):
        assert len(notified[lag]) == len(notified[0])
        for a, b in zip(notified[lag], notified[0]):
            assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    for lag in (1, 3):
        for name in ("trajectory.tum", "graph.g2o", "trajectory_scans.tum", "map.pgm"):
            assert (tmp_path / str(lag) / name).read_bytes() == (tmp_path / "0" / name).read_bytes(), (lag, name)
        assert metrics[lag]["keyframes"] == metrics[0]["keyframes"] > 50
        assert metrics[lag]["loops"] == metrics[0]["loops"]
        assert metrics[lag]["latency_ms"]["loop"]["max_ms"] == 0
    assert metrics[0]["loops"]["searches"] > 0 and metrics[0]["latency_ms"]["loop"]["max_ms"] > 0


def test_local_map_fed_back_from_the_backend_is_the_same_inline_and_on_the_worker(tmp_path):
    """``frontend.icp.replace_map``: the ICP's local map re-placed at the backend's keyframe poses
    ``replace_delay`` (3) keyframes later gives the same outputs inline (lag 0) and on the worker (lag 3),
    and the map is rebuilt (after the loop closures) without errors; it changes the run."""
    from mmwave_slam.eval.run import run_log
    from mmwave_slam.io.bags import write_bag
    from mmwave_slam.sim.simulator import simulate
    from mmwave_slam.sim.world import load_world

    robot, world = load_robot("thesis_3radar"), load_world("thesis_corridor")
    sim = simulate(world, robot, 40.0, seed=1)
    bag = tmp_path / "corr40.mcap"
    write_bag(bag, sim.events, robot, {"world": world.name, "seed": 1, "duration_s": 40.0})
    metrics = {}
    for name, lag, replace in (("off", 0, False), ("inline", 0, True), ("thread", 3, True)):
        cfg = load_slam_config()
        icp = cfg.frontend.icp.model_copy(update={"replace_map": replace})
        cfg = dataclasses.replace(cfg, frontend=cfg.frontend.model_copy(update={"icp": icp}),
                                  pipeline=cfg.pipeline.model_copy(update={"keyframe_lag": lag, "keyframe_worker": "thread"}))
        metrics[name] = run_log(bag, tmp_path / name, config=cfg, progress=False)
    assert metrics["inline"]["icp"]["map_rebuilds"] == metrics["thread"]["icp"]["map_rebuilds"] > 0
    assert "map_rebuilds" not in metrics["off"]["icp"]
    assert not metrics["inline"]["errors"] and not metrics["thread"]["errors"]
    for name in ("trajectory.tum", "graph.g2o", "icp_odometry.tum"):
        assert (tmp_path / "thread" / name).read_bytes() == (tmp_path / "inline" / name).read_bytes(), name
    assert (tmp_path / "off" / "icp_odometry.tum").read_bytes() != (tmp_path / "inline" / "icp_odometry.tum").read_bytes()


def test_keyframe_worker_auto_is_inline_for_a_replay_and_threaded_when_live() -> None:
    """``keyframe_worker: auto`` (the default): a replay as fast as possible runs the keyframe work on
    the frame path (lag 0), a live pipeline on the worker (the configured lag); "thread" / "inline" force it."""
    from mmwave_slam.backend.pipeline import SlamPipeline
    from mmwave_slam.configs.robot import load_robot
    from mmwave_slam.eval.slam_config import load_slam_config

    robot, cfg = load_robot("thesis_3radar"), load_slam_config()
    assert cfg.pipeline.keyframe_worker == "auto" and cfg.pipeline.keyframe_lag == 3
    assert SlamPipeline(robot, cfg).lag == 0
    assert SlamPipeline(robot, cfg, live=True).lag == 3
    for worker, lags in (("thread", (3, 3)), ("inline", (0, 0))):
        forced = dataclasses.replace(cfg, pipeline=cfg.pipeline.model_copy(update={"keyframe_worker": worker}))
        assert (SlamPipeline(robot, forced).lag, SlamPipeline(robot, forced, live=True).lag) == lags


def test_inline_keyframe_work_runs_on_the_two_frames_after_its_icp():
    """Inline (a replay as fast as possible), a keyframe's graph update runs on the merged frame after
    its candidate's and its loop search on the next one, before either frame can close a candidate: no
    frame (but the last, flushed by ``finish``) carries two of ICP, graph update and loop search, and
    the update is returned by the ``process`` of the frame that finished it."""
    from mmwave_slam.sim.simulator import simulate
    from mmwave_slam.sim.world import load_world

    robot, world = load_robot("thesis_3radar"), load_world("thesis_corridor")
    sim = simulate(world, robot, 20.0, seed=1)
    pipe = SlamPipeline(robot, load_slam_config(), np.random.default_rng(0))
    assert pipe.lag == 0
    returned_at: dict[int, int] = {}
    for event in sim.events:
        for upd in pipe.process(event):
            returned_at[upd.key] = len(pipe.frontend.frames) - 1
    pipe.finish()
    frames = pipe.frontend.frames
    icp, graph, loop = (frames.latency_ms(s) > 0 for s in ("icp", "graph", "loop"))
    assert icp.sum() > 20 and graph.sum() > 20 and loop.sum() > 20
    assert not np.any(((icp & graph) | (icp & loop) | (graph & loop))[:-1])
    assert len(returned_at) == len(pipe.updates) - 1 > 20     # all but the last (run by finish)
    for upd in pipe.updates:
        if upd.key in returned_at:
            own = frames.last_of(pipe._candidate_of(upd.key))
            assert returned_at[upd.key] == own + 2 and graph[own + 1] and loop[own + 2]
