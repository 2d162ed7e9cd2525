"""Spatial loop submaps (backend/loop_closure.py ``submap: space``): a corridor driven west and then back
east with a 180 deg, 10 m laser. The eastbound query sees what the
westbound keyframes saw looking towards it from further east, not what its sequential neighbours saw."""

from __future__ import annotations

import numpy as np
import pytest

from mmwave_slam.backend.config import LoopClosureConfig
from mmwave_slam.backend.graph import PoseGraph
from mmwave_slam.backend.keyframes import Keyframe
from mmwave_slam.backend.kinematics import relative_pose, wrap_angle
from mmwave_slam.backend.loop_closure import LoopCloser
from mmwave_slam.backend.loop_verify import verify
from mmwave_slam.backend.scan_view import ScanFans

STEP = 0.5          # m between keyframes (slam_lidar.yaml keyframes.min_distance)


def corridor_points() -> np.ndarray:
    """A straight 2 m wide corridor (walls y = +-1, x in [-25, 25], a point every 5 cm) with 0.3 m deep
    niches at irregular x on alternating sides, so a match is fixed along the corridor too (map frame)."""
    x = np.arange(-25.0, 25.0, 0.05)
    walls = [np.column_stack([x, np.full(len(x), 1.0)]), np.column_stack([x, np.full(len(x), -1.0)])]
    for i, x0 in enumerate([-19.0, -13.5, -9.0, -6.2, -2.0, 1.5, 4.1, 8.8, 12.0]):
        side = 1.0 if i % 2 else -1.0
        d = np.arange(0.0, 0.3, 0.05)
        walls += [np.column_stack([np.full(len(d), x0), side * (1.0 + d)]),
                  np.column_stack([np.full(len(d), x0 + 0.6), side * (1.0 + d)])]
    return np.concatenate(walls)


def laser_scan(world: np.ndarray, pose: np.ndarray, max_range: float = 10.0) -> np.ndarray:
    """Points (N, 2, base_link) of ``world`` a 180 deg laser at ``pose`` (x, y, yaw) sees: in front of it
    and within ``max_range`` (a straight corridor's walls do not occlude each other)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = world - pose[:2]
    local = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
    return local[(local[:, 0] > 0) & (np.hypot(local[:, 0], local[:, 1]) <= max_range)]


@pytest.fixture(scope="module")
def there_and_back():
    """True poses (K, 3) and scans: west along y = 0 from x = 10 to -10, then east back to 10."""
    world = corridor_points()
    xs = np.arange(10.0, -10.0 - 1e-9, -STEP)
    west = np.column_stack([xs, np.zeros(len(xs)), np.full(len(xs), np.pi)])
    east = np.column_stack([xs[::-1][1:], np.zeros(len(xs) - 1), np.zeros(len(xs) - 1)])
    poses = np.concatenate([west, east])
    return poses, [laser_scan(world, p) for p in poses]


def closer_for(poses, scans, cfg: LoopClosureConfig) -> LoopCloser:
    """A loop closer over a graph at the true poses (odometry = truth)."""
    graph = PoseGraph()
    closer = LoopCloser(graph, cfg)
    travelled = 0.0
    for key, (pose, xy) in enumerate(zip(poses, scans)):
        graph.add_pose(key, pose)
        if key:
            graph.add_between(key - 1, key, relative_pose(poses[key - 1], pose), np.eye(3) * 1e-6)
            travelled += float(np.hypot(*(pose[:2] - poses[key - 1, :2])))
        graph.update()
        closer.add_keyframe(Keyframe(key, float(key), np.array(pose), None, travelled, xy))
    return closer


def test_space_submap_keys_reach_along_the_corridor_and_respect_eligibility(there_and_back):
    poses, scans = there_and_back
    cfg = LoopClosureConfig(submap="space", submap_radius=4.0, submap_cell=1.0, submap_max_keyframes=40,
                            submap_line_of_sight=False)
    closer = closer_for(poses, scans, cfg)
    west = int(np.sum(poses[:, 2] == np.pi))
    match = int(np.argmin(np.abs(poses[:west, 0])))  # westbound at x = 0
    seq = set(range(match - cfg.submap_keyframes, match + cfg.submap_keyframes + 1))
    eligible = np.arange(len(poses)) < west           # the whole westbound pass, as for an eastbound query
    keys = closer.submap_keys(match, eligible)
    x = poses[keys, 0]
    assert seq <= set(keys)
    assert np.all(np.abs(x) <= 4.0 + 1e-9) and x.max() >= 3.5 and x.min() <= -3.5
    # thinned to one keyframe per 1 m cell (and heading quadrant) besides the sequential neighbours
    extra = sorted(set(keys) - seq)
    assert len(extra) == len({int(np.floor(poses[k, 0])) for k in extra})
    # keyframes not eligible for the query (the eastbound pass) never enter, and the cap holds
    assert all(k < west for k in keys)
    capped = closer_for(poses, scans, cfg.model_copy(update={"submap_max_keyframes": 2}))
    assert len(set(capped.submap_keys(match, eligible)) - seq) <= 2
    assert closer.submap_keys(match, eligible) == keys            # deterministic
    # span: only the candidate's own pass (both passes allowed here; the eastbound one lies ~40 keys away)
    both = closer.submap_keys(match)
    assert any(k >= west for k in both)
    spanned = closer_for(poses, scans, cfg.model_copy(update={"submap_span": 10})).submap_keys(match)
    assert spanned and all(abs(k - match) <= 10 for k in spanned) and set(spanned) <= set(both)
    # line of sight: only the westbound keyframes east of the candidate look towards it
    sight = closer_for(poses, scans, cfg.model_copy(update={"submap_line_of_sight": True}))
    extra = sorted(set(sight.submap_keys(match, eligible)) - seq)
    assert extra and np.all(poses[extra, 0] > poses[match, 0])


def test_line_of_sight_is_blocked_by_a_nearer_hit_and_needs_the_field_of_view():
    """A 180 deg scan at the origin facing +x with a wall at x = 2 (|y| < 1): a point at x = 3 behind the
    wall is blocked, one at x = 1.5 in front of it is open, x = 5 past the wall's end (y = 2) is open
    (no return there), and a point behind the scanner (x = -1) is outside its field of view."""
    bearings = np.radians(np.arange(-90, 90, 1.0))
    r = np.where(np.abs(2.0 * np.tan(bearings)) < 1.0, 2.0 / np.cos(bearings), np.inf)
    ok = np.isfinite(r)
    scan = np.column_stack([r[ok] * np.cos(bearings[ok]), r[ok] * np.sin(bearings[ok])])
    scan = np.concatenate([scan, [[0.0, -4.0], [0.0, 4.0]]])          # the side walls bound the field of view
    fans = ScanFans.build(np.zeros((1, 3)), [scan])
    pts = np.array([[3.0, 0.0], [1.5, 0.2], [5.0, 4.0], [-1.0, 0.0]])
    assert fans.open_towards(pts, np.radians(2.0), 0.0)[0].tolist() == [False, True, True, False]


def test_reversed_revisit_passes_with_a_space_submap_only(there_and_back):
    """Sequential submap (westbound +-3 m, all looking west): the eastbound query's view is mostly
    unseen, fitness below 0.6. Space submap (westbound keyframes within 8 m): accepted, right pose."""
    poses, scans = there_and_back
    west = int(np.sum(poses[:, 2] == np.pi))
    query = west + int(np.argmin(np.abs(poses[west:, 0])))     # eastbound at x = 0
    match = int(np.argmin(np.abs(poses[:west, 0])))            # westbound at x = 0
    eligible = np.arange(len(poses)) < west
    truth = relative_pose(poses[match], poses[query])
    guesses = np.array([truth + [0.05, -0.1, 0.03]])
    out = {}
    for mode in ("sequence", "space"):
        cfg = LoopClosureConfig(submap=mode, submap_radius=8.0, yaw_guesses=(0.0,), shift_guesses=(0.0,))  # line of sight on
        closer = closer_for(poses, scans, cfg)
        out[mode] = verify(closer.local_cloud(query), closer._target(match, eligible), guesses, cfg)
    assert out["sequence"][0] == "poor_fitness" and out["sequence"][3] < 0.55, out["sequence"][::3]   # measured 0.49
    reason, pose, _, fitness, _ = out["space"]
    assert reason == "accepted" and fitness > 0.8, (reason, fitness)       # measured 0.87
    assert np.hypot(*(pose[:2] - truth[:2])) < 0.05 and abs(wrap_angle(pose[2] - truth[2])) < 0.01
