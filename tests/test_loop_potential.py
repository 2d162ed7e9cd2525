"""eval/loop_potential.py: true scan overlap of keyframe pairs, view-point ranks, oracle loops, and the
verification of true pairs on a simulated revisit (docs/backend.md "One radar: loops by what was seen")."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np

from mmwave_slam.backend.config import LoopClosureConfig
from mmwave_slam.backend.kinematics import relative_pose
from mmwave_slam.eval.loop_potential import keyframe_ate, map_overlap, oracle_ate, true_overlap, view_rank

# three walls (x0, y0, x1, y1): east x = 5, north y = 8, south y = -7
WALLS = [(5.0, -2.0, 5.0, 2.0), (-2.0, 8.0, 2.0, 8.0), (-1.0, -7.0, 6.0, -7.0)]


def _sense(pose, max_range: float = 4.2, fov: float = np.radians(60)) -> np.ndarray:
    """A forward sensor (base_link frame): wall points every 5 cm within range and +-fov of the heading."""
    pts = np.concatenate([np.column_stack([np.linspace(x0, x1, 200), np.linspace(y0, y1, 200)]) for x0, y0, x1, y1 in WALLS])
    rel = pts - pose[:2]
    bearing = np.arctan2(rel[:, 1], rel[:, 0]) - pose[2]
    bearing = np.arctan2(np.sin(bearing), np.cos(bearing))
    seen = (np.hypot(*rel.T) <= max_range) & (np.abs(bearing) <= fov)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return rel[seen] @ np.array([[c, -s], [s, c]])      # world offset -> base_link (R^T applied row-wise)


def test_forward_sensor_revisiting_a_wall_from_another_place():
    # k0 looks at the east wall from (2, 0); k1 at the north wall; k2 stands 0.7 m from k3 but looks south;
    # k3 comes back 3 m from k0 at 45 deg and sees the east wall again
    poses = np.array([[2.0, 0.0, 0.0], [0.0, 5.0, np.pi / 2], [3.0, -3.5, -np.pi / 2], [2.5, -3.0, np.pi / 4]])
    clouds = [_sense(p) for p in poses]
    assert all(len(c) >= 40 for c in clouds)
    cfg = LoopClosureConfig(skip_keyframes=1, skip_distance=0.5, submap_keyframes=0)
    pairs = true_overlap(poses, clouds, [0.0, 6.0, 14.0, 15.0], cfg)
    got = {(int(q), int(m)): (f, d) for q, m, f, d in zip(pairs.query, pairs.match, pairs.fitness, pairs.distance)}
    assert set(got) == {(1, 0), (2, 0), (2, 1), (3, 0), (3, 1), (3, 2)}     # older by >= 1 keyframe and 0.5 m
    assert got[(3, 0)][0] == 1.0 and abs(got[(3, 0)][1] - np.hypot(0.5, 3.0)) < 1e-9
    assert max(got[(3, 1)][0], got[(3, 2)][0], got[(1, 0)][0], got[(2, 1)][0]) == 0.0   # other walls
    assert pairs.best_per_query(0.5) == [(3, 0)]
    # the position gate proposes k2 first (0.7 m away); a view point 2 m ahead proposes k0
    assert view_rank(pairs, poses, [(3, 0)], 0.0).tolist() == [1]
    assert view_rank(pairs, poses, [(3, 0)], 2.0).tolist() == [0]
    # against all older keyframes at once: k3 finds the east wall, k2 (south wall, never seen before) nothing
    queries, fitness = map_overlap(poses, clouds, [0.0, 6.0, 14.0, 15.0], cfg)
    assert queries.tolist() == [1, 2, 3] and fitness.tolist() == [0.0, 0.0, 1.0]


def _circle_graph(yaw_bias: float):
    """20 poses on a 3 m circle; odometry factors with a yaw bias per step (rad) -> graph, initial, truth."""
    a = np.linspace(0, 2 * np.pi, 21)[:-1]
    truth = np.column_stack([3 * np.cos(a), 3 * np.sin(a), a + np.pi / 2])
    graph, init = gtsam.NonlinearFactorGraph(), gtsam.Values()
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.01, 0.01, 0.01]))
    pose = truth[0]
    init.insert(0, gtsam.Pose2(*pose))
    for k in range(1, len(truth)):
        d = relative_pose(truth[k - 1], truth[k]) + [0.0, 0.0, yaw_bias]
        graph.add(gtsam.BetweenFactorPose2(k - 1, k, gtsam.Pose2(*d), noise))
        pose = np.array(gtsam.Pose2(*pose).compose(gtsam.Pose2(*d)).translation().tolist()
                        + [gtsam.Pose2(*pose).compose(gtsam.Pose2(*d)).theta()])
        init.insert(k, gtsam.Pose2(*pose))
    return graph, init, truth


def test_oracle_loops_remove_drift_and_truth_scores_zero():
    graph, init, truth = _circle_graph(0.03)
    values = gtsam.Values()
    for k, p in enumerate(truth):
        values.insert(k, gtsam.Pose2(*p))
    assert keyframe_ate(values, truth) < 1e-9
    drift = oracle_ate(graph, init, truth, [], (0.05, 0.05, 0.02))
    closed = oracle_ate(graph, init, truth, [(19, 0), (15, 2)], (0.05, 0.05, 0.02))
    assert drift > 0.3 and closed < 0.3 * drift


def test_revisit_in_the_same_direction_verifies_at_the_truth(tmp_path):
    """A 1-radar robot driving a 2.3 x 1.6 m rectangle twice in lab_room: the second lap's keyframes truly see
    what the first saw, from the same heading, and the verification started at the truth stays there (unlike
    lab_room's default route, where the pairs are 3.7-5 m apart at 90-180 deg: docs/backend.md)."""
    from mmwave_slam.configs.robot import load_robot
    from mmwave_slam.io.bags import write_bag
    from mmwave_slam.sim.simulator import simulate
    from mmwave_slam.sim.world import load_world
    from mmwave_slam.backend.keyframes import planar_xy
    from mmwave_slam.eval.loop_potential import best_near_guess, run, verify_pairs

    robot, world = load_robot("turtlebot3_1radar"), load_world("lab_room")
    lap = [[3.5, 1.2], [3.5, 2.8], [1.2, 2.8], [1.2, 1.2]]
    world = dataclasses.replace(world, routes={"default": np.array([[1.2, 1.2]] + lap * 2, dtype=float)})
    sim = simulate(world, robot, 60.0, seed=3)
    bag = tmp_path / "rect.mcap"
    write_bag(bag, sim.events, robot, {"world": "lab_room", "seed": 3, "duration_s": 60.0})
    pipe, truth = run(bag)
    closer = pipe.backend.loops
    clouds = [planar_xy(pipe.keyframe_scan(kf.key)) for kf in closer.keyframes]
    pairs = true_overlap(truth, clouds, [kf.travelled for kf in closer.keyframes], closer.config)
    best = pairs.best_per_query(0.8)
    assert len(best) >= 10                                      # the whole second lap overlaps the first
    near = [(q, m) for q, m in best if np.hypot(*(truth[q, :2] - truth[m, :2])) < 1.0]
    assert len(near) >= 0.8 * len(best)
    rows = verify_pairs(closer, near[:8], truth)
    errors = np.array([r["from_truth_error"] for r in rows])
    assert np.median(errors) < 0.1, errors
    # and the best-scoring registration around the guess is the truth for most pairs (measured 11 of 12 with the
    # +-0.9 m grid; on lab_room's default route 0 of 18: 0.15-1.3 m off, docs/backend.md)
    grid = best_near_guess(closer, near[::4], truth, shifts=(-0.6, -0.3, 0.0, 0.3, 0.6), yaws=np.radians([-6, -3, 0, 3, 6]))
    assert np.mean([r["best_error"] < 0.1 for r in grid]) >= 0.7, grid
    pipe.close()
