"""Scan fans (backend/scan_view.py) and the "visible" loop fitness (backend/loop_verify.py)."""

from __future__ import annotations

import numpy as np
import pytest

from mmwave_slam.backend.config import LoopClosureConfig
from mmwave_slam.backend.loop_verify import _Target, verify, visible_fitness
from mmwave_slam.backend.scan_view import ScanFans


def wall_scan(distance: float, half_fov_deg: float = 45.0) -> np.ndarray:
    """Hits (N, 2) of a wall x = ``distance`` seen from the origin at 1 deg beams within +-half_fov."""
    b = np.radians(np.arange(-half_fov_deg, half_fov_deg + 0.5, 1.0))
    return np.column_stack([np.full(b.size, distance), distance * np.tan(b)])


def test_fan_covers_free_space_and_hits_but_not_behind_or_outside():
    fans = ScanFans.build(np.zeros((1, 3)), [wall_scan(2.0)])
    pts = np.array([[1.0, 0.0], [2.0, 0.5], [3.0, 0.0], [-1.0, 0.0], [1.0, 1.5], [2.2, 0.0]])
    # free space, a hit, behind the wall, behind the sensor, outside the fov, within the margin
    assert fans.covers(pts, beam_gap=np.radians(2.0), margin=0.3).tolist() == [True, True, False, False, False, True]


def test_fan_follows_the_scan_pose_and_leaves_bearing_gaps_unseen():
    hits = wall_scan(2.0)
    gap = np.abs(np.degrees(np.arctan2(hits[:, 1], hits[:, 0]))) > 10.5   # no returns within +-10 deg
    fans = ScanFans.build(np.array([[5.0, 0.0, np.pi]]), [hits[gap]])      # at x = 5 facing -x
    pts = np.array([[4.0, 0.0], [4.0, 0.7], [6.0, 0.7], [4.0, -0.7]])
    # the gap straight ahead, inside the fan at +-19 deg (both sides), behind the sensor
    assert fans.covers(pts, beam_gap=np.radians(2.0), margin=0.3).tolist() == [False, True, False, True]
    with pytest.raises(ValueError):
        ScanFans.build(np.zeros((2, 3)), [hits])


def room_scan(n: int) -> np.ndarray:
    """A 4 x 4 m room (walls at x, y = +-2) sampled every 5 cm, as hits from its centre."""
    s = np.linspace(-2.0, 2.0, n)
    return np.concatenate([np.column_stack([np.full(n, 2.0), s]), np.column_stack([np.full(n, -2.0), s]),
                           np.column_stack([s, np.full(n, 2.0)]), np.column_stack([s, np.full(n, -2.0)])])


def test_visible_fitness_ignores_what_the_submap_never_saw():
    """The query saw the whole room; the submap's scan only its front half (x > 0, a 180 deg laser facing
    +x). Raw fitness counts the back half against the match (0.5); the visible fitness does not."""
    room = room_scan(81)
    front = room[room[:, 0] > 0.05]
    cfg_all = LoopClosureConfig(min_fitness=0.6, max_rmse=0.12)
    cfg_vis = LoopClosureConfig(min_fitness=0.6, max_rmse=0.12, fitness_over="visible", min_visible=0.3)
    target = _Target.build(front, cfg_vis, ScanFans.build(np.zeros((1, 3)), [front]))
    fit, seen = visible_fitness(room, target, np.zeros(3), cfg_vis)
    assert fit == pytest.approx(1.0) and 0.45 < seen < 0.6
    guesses = np.array([[0.05, -0.03, 0.02]])
    assert verify(room, target, guesses, cfg_all)[0] == "poor_fitness"
    reason, pose, _, fitness, _ = verify(room, target, guesses, cfg_vis)
    assert reason == "accepted" and fitness > 0.95 and np.allclose(pose, 0.0, atol=0.02)
    # a query mostly outside the submap's view is refused for low overlap, not accepted on a few points
    cfg_strict = cfg_vis.model_copy(update={"min_visible": 0.7})
    assert verify(room, target, guesses, cfg_strict)[0] == "low_overlap"
    # a wrong pose puts the query's front walls in the submap's free space: they count against it
    assert visible_fitness(room, target, np.array([-0.6, 0.6, 0.0]), cfg_vis)[0] < 0.2   # measured 0.12


def test_loop_closer_builds_fans_for_visible_fitness():
    """The loop closer's submap targets carry the scans' fans only when the visible fitness is on."""
    from mmwave_slam.backend.graph import PoseGraph
    from mmwave_slam.backend.keyframes import Keyframe
    from mmwave_slam.backend.loop_closure import LoopCloser

    graph = PoseGraph()
    room = room_scan(41)
    for key in range(3):
        graph.add_pose(key, (0.1 * key, 0.0, 0.0))
        if key:
            graph.add_between(key - 1, key, (0.1, 0.0, 0.0), np.eye(3) * 1e-4)
        graph.update()
    for cfg, has in [(LoopClosureConfig(), False), (LoopClosureConfig(fitness_over="visible"), True)]:
        closer = LoopCloser(graph, cfg)
        for key in range(3):
            closer.add_keyframe(Keyframe(key, float(key), np.array([0.1 * key, 0.0, 0.0]), None, 0.1 * key, room - [0.1 * key, 0]))
        target = closer._target(1)
        assert (target.fans is not None) == has
        if has:
            assert len(target.fans.poses) == 3 and np.allclose(target.fans.poses[0], [-0.1, 0.0, 0.0], atol=1e-6)
            assert target.fans.covers(np.array([[0.0, 0.0], [5.0, 0.0]]), np.radians(10.0), 0.3).tolist() == [True, False]
