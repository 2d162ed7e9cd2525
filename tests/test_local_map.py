"""The ICP's local map: scans remembered with their poses, re-placed at better poses (frontend/local_map.py)."""

from __future__ import annotations

import numpy as np
import pytest

from mmwave_slam.frontend.geometry import relative_pose, se2, transform_xy
from mmwave_slam.frontend.icp import compose
from mmwave_slam.frontend.local_map import LocalMap


def _scans(n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """``n`` scans of 60 planar points (base_link, z = 0) within 3 m."""
    return [np.column_stack([rng.uniform(-3, 3, (60, 2)), np.zeros(60)]) for _ in range(n)]


def _cloud(m: LocalMap) -> np.ndarray:
    pts = m.point_cloud()[:, :2]
    return pts[np.lexsort(pts.T[::-1])]


def _built(scans, poses) -> LocalMap:
    m = LocalMap(0.1, 6.0, 20)
    for i, (points, pose) in enumerate(zip(scans, poses)):
        m.update(points, pose, float(i))
    return m


def test_replace_puts_the_scans_at_the_given_poses_and_keeps_the_newer_ones():
    rng = np.random.default_rng(3)
    scans = _scans(5, rng)
    truth = np.array([[0, 0, 0], [0.3, 0.02, 0.1], [0.6, 0.08, 0.2], [0.9, 0.15, 0.3], [1.2, 0.25, 0.4]], float)
    drift = np.array([compose(p, [0.01 * i, -0.005 * i, 0.01 * i]) for i, p in enumerate(truth)])
    m = _built(scans, drift)
    # the truth of scans 0, 1 and 3 in another frame: re-placed rigidly onto scan 3's pose
    frame = np.array([5.0, -2.0, 1.0])
    given = np.array([compose(frame, truth[i]) for i in (0, 1, 3)])
    assert m.replace([0.0, 1.0, 3.0, 99.0], np.vstack([given, [[7.0, 7.0, 7.0]]]))   # t = 99: no such scan
    assert m.rebuilds == 1
    np.testing.assert_allclose(m.poses[3], drift[3], atol=1e-12)   # the anchor stays
    np.testing.assert_allclose(m.poses[4], drift[4], atol=1e-12)   # after the anchor: unchanged
    for i in (0, 1):                                              # relative to the anchor: the truth's
        np.testing.assert_allclose(relative_pose(m.poses[3], m.poses[i]), relative_pose(truth[3], truth[i]), atol=1e-12)
    # scan 2 (not given) keeps its chain pose relative to scan 1, the newest given one before it
    np.testing.assert_allclose(relative_pose(m.poses[1], m.poses[2]), relative_pose(drift[1], drift[2]), atol=1e-12)
    # the map holds the scans' points at the new poses: as if built there from the start
    np.testing.assert_allclose(_cloud(m), _cloud(_built(scans, m.poses)), atol=1e-9)
    world0 = transform_xy(se2(m.poses[0]), scans[0][:, :2])    # scan 0 went in first: nearly all of it kept
    cloud = m.point_cloud()[:, :2]
    assert np.mean(np.hypot(*(cloud[:, None, :] - world0[None, :, :]).transpose(2, 0, 1)).min(axis=0) < 1e-9) > 0.9


def test_replace_without_a_change_or_a_match_keeps_the_map():
    rng = np.random.default_rng(4)
    scans = _scans(3, rng)
    poses = np.array([[0, 0, 0], [0.4, 0, 0.1], [0.8, 0.1, 0.2]], float)
    m = _built(scans, poses)
    before = _cloud(m)
    frame = np.array([1.0, 2.0, -0.5])
    same = np.array([compose(frame, p) for p in poses])           # the same geometry in another frame
    assert not m.replace([0.0, 1.0, 2.0], same, min_shift=1e-6)
    assert not m.replace([5.0], same[:1])
    assert m.rebuilds == 0
    np.testing.assert_array_equal(_cloud(m), before)
    # a 1 cm move is below a 2 cm threshold, above a 5 mm one
    moved = same.copy()
    moved[0, 0] += 0.01
    assert not m.replace([0.0, 1.0, 2.0], moved, min_shift=0.02)
    assert m.replace([0.0, 1.0, 2.0], moved, min_shift=0.005)


def test_far_scans_are_forgotten():
    rng = np.random.default_rng(5)
    m = LocalMap(0.1, 2.0, 20)
    for i, points in enumerate(_scans(6, rng)):
        m.update(points, [1.0 * i, 0.0, 0.0], float(i))
    assert m.times == [1.0, 2.0, 3.0, 4.0, 5.0]                   # scan 0 is 5 m > 2 x 2 m away
    few = LocalMap(0.1, 6.0, 20, remember=2)
    for i, points in enumerate(_scans(4, rng)):
        few.update(points, [0.1 * i, 0.0, 0.0], float(i))
    assert few.times == [2.0, 3.0]                                # the newest 2


def test_a_map_that_does_not_remember_is_the_plain_voxel_map():
    rng = np.random.default_rng(6)
    scans = _scans(3, rng)
    poses = np.array([[0, 0, 0], [0.4, 0, 0.1], [0.8, 0.1, 0.2]], float)
    plain = LocalMap(0.1, 6.0, 20, remember=0)
    for i, (points, pose) in enumerate(zip(scans, poses)):
        plain.update(points, pose, float(i))
    assert plain.times == [] and not plain.replace([0.0], poses[:1] + 1.0)
    np.testing.assert_array_equal(_cloud(plain), _cloud(_built(scans, poses)))


def test_map_feedback_applies_the_estimate_made_delay_keyframes_earlier():
    """MapFeedback: the estimate kept after keyframe k is used when keyframe k + delay is added, once;
    older ones are dropped; keyframes the local map no longer holds are not asked for."""
    from types import SimpleNamespace

    from mmwave_slam.backend.map_feedback import MapFeedback

    calls = []
    icp = SimpleNamespace(local_map=SimpleNamespace(times=[]),
                          replace_map=lambda times, poses: calls.append((list(times), poses.copy())) or True)
    backend = SimpleNamespace(keyframe_poses=lambda keys: np.array([[k, 0.0, 0.0] for k in keys], dtype=float))
    fb = MapFeedback(SimpleNamespace(icp=icp), backend, delay=2)
    with pytest.raises(ValueError):
        MapFeedback(SimpleNamespace(icp=icp), backend, delay=-1)
    for key in range(5):
        icp.local_map.times = [float(k) for k in range(max(0, key - 1), key + 1)]   # holds the last 2
        near = fb.near(key, float(key))
        assert [k for k, _ in near] == list(range(max(0, key - 1), key + 1))
        assert fb.feed(key) == (key >= 2)
        fb.keep(key, fb.estimate(near))
    assert [c[0] for c in calls] == [[0.0], [0.0, 1.0], [1.0, 2.0]]     # made after keys 0, 1, 2
    np.testing.assert_array_equal(calls[-1][1][:, 0], [1.0, 2.0])
    assert fb.estimate([]) is None and not fb.feed(99)                  # nothing kept for 97
