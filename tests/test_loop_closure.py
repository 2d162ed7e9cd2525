"""Loop closure on a simulated thesis_corridor run (there and back): verified loops are true,
place recognition finds revisits the pose gate cannot, wrong loops do not wreck the graph."""

from __future__ import annotations

import numpy as np
import pytest

from mmwave_slam.backend.config import BackendConfig, LoopClosureConfig, load_backend_config
from mmwave_slam.backend.kinematics import relative_pose, wrap_angle
from mmwave_slam.backend.loop_closure import REASONS, LoopRecord
from mmwave_slam.backend.loop_verify import verify
from mmwave_slam.backend.place_recognition import PlaceDatabase, shifted_distance
from mmwave_slam.backend.graph_backend import GraphBackend, KeyframeInput, OnlineBackend
from mmwave_slam.backend.pipeline import PipelineSettings
from mmwave_slam.backend.frontend_chain import FrontendChain
from mmwave_slam.configs.robot import load_robot
from mmwave_slam.frontend.config import load_frontend_config
from mmwave_slam.sim.simulator import simulate
from mmwave_slam.sim.world import load_world


@pytest.fixture(scope="module")
def corridor():
    """100 s of the corridor route (9 m -> -12 m and back) through merge, keyframes and ICP."""
    robot = load_robot("thesis_3radar")
    run = simulate(load_world("thesis_corridor"), robot, 100.0, seed=3, route="corridor")
    items = keyframe_inputs(run.events, robot)
    truth = run.trajectory.pose_at(np.array([i.keyframe.t for i in items]))
    return items, truth


def keyframe_inputs(events, robot) -> list[KeyframeInput]:
    """The pipeline's frontend chain and keyframe selection (no graph) over ``events``."""
    cfg = PipelineSettings(load_frontend_config(), load_backend_config())
    chain = FrontendChain(robot, cfg.frontend, cfg.backend.kinematics, cfg.pipeline.pose_odometry,
                          np.random.default_rng(0))
    select = GraphBackend(cfg.backend).select
    cands = [c for e in events for c in chain.process(e)] + chain.finish()
    return [item for item in map(select, cands) if item is not None]


def run_backend(items, config: BackendConfig) -> OnlineBackend:
    backend = OnlineBackend(config)
    for item in items:
        backend.add(item)
    return backend


def ate(poses: np.ndarray, truth: np.ndarray) -> float:
    """RMSE (m) of positions after expressing both trajectories in their first pose's frame."""
    a, b = relative_pose(poses[0], poses), relative_pose(truth[0], truth)
    return float(np.sqrt(np.mean(np.sum((a[:, :2] - b[:, :2]) ** 2, axis=1))))


def loop_error(rec: LoopRecord, truth: np.ndarray) -> float:
    true = relative_pose(truth[rec.match], truth[rec.query])
    return float(np.hypot(*(rec.delta[:2] - true[:2])))


@pytest.fixture(scope="module")
def closed(corridor):
    items, _ = corridor
    return run_backend(items, load_backend_config())


def test_verified_loops_are_true_and_reduce_drift(corridor, closed):
    items, truth = corridor
    counts = closed.loops.counts()
    assert set(counts) == set(REASONS) and sum(counts.values()) == len(closed.loops.records)
    accepted = [r for r in closed.loops.records if r.accepted]
    assert len(accepted) >= 5, counts
    assert max(loop_error(r, truth) for r in accepted) < 0.3
    assert all(r.chi2 <= closed.config.loop_closure.residual_chi2 for r in accepted)
    assert len(closed.graph.factors("loop")) == len(accepted)
    # every rejected "inconsistent" loop was removed from iSAM2 again
    assert all(not closed.graph.records[r.factor_id].active for r in closed.loops.records if r.reason == "inconsistent")
    odometry = np.array([i.keyframe.odom for i in items])
    assert ate(closed.graph.poses(), truth) < 0.5 * ate(odometry, truth)


def test_place_recognition_finds_revisit_after_drift(corridor):
    """A 2.5 m / 0.5 rad jump (a kidnap the wheels report with a large covariance) moves the
    estimate far from the outbound keyframes; with the pose gate off, scan context alone finds
    the revisits, and the verified loops are true."""
    items, truth = corridor
    jump = len(items) // 2 + 5
    bad = items[jump]
    kicked = KeyframeInput(bad.keyframe, bad.wheel_delta + np.array([0.0, 2.5, 0.5]), np.diag([4.0, 4.0, 1.0]), None)
    drifted = items[:jump] + [kicked] + items[jump + 1:]
    cfg = load_backend_config()
    cfg = cfg.model_copy(update={"loop_closure": cfg.loop_closure.model_copy(update={"max_pose_candidates": 0})})
    backend = run_backend(drifted, cfg)
    accepted = [r for r in backend.loops.records if r.accepted]
    assert accepted and all(r.source == "place" for r in accepted)
    # lateral and yaw errors are small; along the corridor, matches of opposite-direction passes
    # were seen up to ~1 m off (docs/backend.md, "Loop closure": open problem)
    for r in accepted:
        err = r.delta - relative_pose(truth[r.match], truth[r.query])
        assert abs(err[1]) < 0.1 and abs(wrap_angle(err[2])) < 0.05 and abs(err[0]) < 1.5, err
    # the estimate recovers from the jump
    no_loops = run_backend(drifted, cfg.model_copy(update={"loop_closure": cfg.loop_closure.model_copy(
        update={"enabled": False})}))
    assert ate(backend.graph.poses(), truth) < 0.5 * ate(no_loops.graph.poses(), truth)


def test_injected_false_loops_do_not_wreck_the_map(corridor, closed):
    """10 % wrong loops (a return-leg keyframe claimed to sit at an outbound keyframe 3-15 m away,
    the corridor's aliasing) inserted like verified ones: they are removed, the map stays put."""
    items, truth = corridor
    rng = np.random.default_rng(11)
    true_loops = [r for r in closed.loops.records if r.accepted]
    n_false = max(2, round(0.1 * len(true_loops)))
    backend = OnlineBackend(load_backend_config().model_copy(
        update={"loop_closure": LoopClosureConfig(enabled=False)}))
    by_query: dict[int, list[LoopRecord]] = {}
    for r in true_loops:
        by_query.setdefault(r.query, []).append(r)
    late = [k for k in range(len(items)) if k > len(items) // 2]
    false_at = set(rng.choice(late, size=n_false, replace=False).tolist())
    inserted_false = []
    for item in items:
        backend.add(item)
        key = item.keyframe.key
        for r in by_query.get(key, []):
            backend.loops.insert(LoopRecord(r.query, r.match, r.source, "", r.delta, r.covariance))
        if key in false_at:
            far = [m for m in range(key - 30) if 3.0 < np.hypot(*(truth[m, :2] - truth[key, :2])) < 15.0]
            match = int(rng.choice(far))
            delta = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.1, 0.1), np.pi * rng.integers(0, 2)])
            delta[2] = wrap_angle(delta[2])
            inserted_false.append(backend.loops.insert(LoopRecord(key, match, "place", "", delta,
                                                                  np.diag([0.05, 0.05, 0.02]) ** 2)))
    assert all(r.reason == "inconsistent" for r in inserted_false)
    assert abs(ate(backend.graph.poses(), truth) - ate(closed.graph.poses(), truth)) < 0.05


def test_verify_rejects_unrelated_scans_and_accepts_itself(corridor):
    items, _ = corridor
    cfg = LoopClosureConfig()
    a, b = items[20].keyframe.xy, items[60].keyframe.xy
    reason, pose, cov, fitness, _ = verify(a, a, np.array([[0.2, -0.1, 0.1]]), cfg)
    assert reason == "accepted" and np.allclose(pose, 0.0, atol=0.03) and fitness > 0.95
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    reason, *_ = verify(a, b + np.array([20.0, 20.0]), np.array([[0.0, 0.0, 0.0]]), cfg)
    assert reason == "poor_fitness"


def test_scan_context_is_rotation_invariant():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-5, 5, (400, 2))
    db = PlaceDatabase(12, 36, 6.0)
    db.add(0, pts)
    db.add(1, rng.uniform(-5, 5, (400, 2)))
    yaw = 0.7
    c, s = np.cos(yaw), np.sin(yaw)
    query = pts @ np.array([[c, -s], [s, c]])  # the same place seen from a frame turned by +yaw
    best = db.query(query, limit=2)
    assert best[0].key == 0 and best[0].distance < 0.05 < best[1].distance
    assert best[0].yaw == pytest.approx(yaw, abs=2 * np.pi / 36)
    dist, _ = shifted_distance(db.describe(query), np.zeros((1, 12, 36)))
    assert dist[0] == 1.0  # nothing in common with an empty descriptor
    with pytest.raises(ValueError, match="rings"):
        PlaceDatabase(1, 36, 6.0)


def test_loop_search_work_is_bounded_on_the_60s_corridor():
    """Regression guard for the per-frame latency: on the default 60 s corridor run (seed 1) every
    search verifies at most ``max_candidates`` candidates, searches come at most every
    ``min_interval`` keyframes, and each verified submap is prepared once (asserted on work, not
    wall time: the machine is shared)."""
    robot = load_robot("thesis_3radar")
    run = simulate(load_world("thesis_corridor"), robot, 60.0, seed=1)
    items = keyframe_inputs(run.events, robot)
    cfg = load_backend_config()
    backend = run_backend(items, cfg)
    lc, work = cfg.loop_closure, backend.loops.work()
    assert work["searches"] >= 1 and work["verified"] >= 1, work
    assert work["max_verified_per_search"] <= lc.max_candidates
    assert work["verified"] <= lc.max_candidates * work["searches"]
    assert work["searches"] <= len(items) / lc.min_interval + 1
    assert work["submaps_built"] <= work["verified"]
    assert sum(backend.loops.counts().values()) == work["verified"] == len(backend.loops.records)
    # iSAM2 updates: one per keyframe, one per inserted loop and one more when it is removed again, one per
    # re-expression of the early wheel factors (backend/wheel_recalibration.py)
    inserted = [r for r in backend.loops.records if r.factor_id is not None]
    removed = sum(r.reason == "inconsistent" for r in inserted)
    assert len(backend.graph.update_seconds) == len(items) + len(inserted) + removed + backend.recalibration.updates


def test_degenerate_corridor_match_is_inflated_along_the_axis():
    """Two parallel walls (a corridor along x): the match fixes y and yaw, not x. The degeneracy
    ratio is small, inflation raises only the along-axis variance, the refusal threshold refuses."""
    from mmwave_slam.backend.loop_verify import _Target, degeneracy, inflate_weak_direction, register_starts
    x = np.arange(-3.0, 3.0, 0.05)
    walls = np.concatenate([np.column_stack([x, np.full_like(x, 0.75)]), np.column_stack([x, np.full_like(x, -0.75)])])
    cfg = LoopClosureConfig(degenerate_ratio=0.05, weak_variance=1.0)
    target = _Target.build(walls, cfg)
    source = walls[::2] + np.array([0.0, 0.04])                         # seen 4 cm off across the corridor
    poses, fitness, rmse, score = register_starts(source, target, np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.05]]), cfg)
    assert poses.shape == (2, 3) and abs(poses[0, 1] + 0.04) < 0.005 and fitness[0] == 1.0
    reason, pose, cov, *_ = verify(source, walls, np.array([[0.0, 0.0, 0.0]]), cfg)
    assert reason == "accepted"
    ratio, weak = degeneracy(cov)
    assert ratio < 0.05 and abs(abs(weak[0]) - 1.0) < 1e-3             # weak direction = corridor axis
    assert cov[0, 0] >= 0.99 and cov[1, 1] < 0.01
    inflated = inflate_weak_direction(cov, cfg.model_copy(update={"degenerate_ratio": 0.0}))
    assert inflated is cov                                              # off: unchanged
    reason, *_ = verify(source, walls, np.array([[0.0, 0.0, 0.0]]), cfg.model_copy(update={"min_degeneracy_ratio": 0.05}))
    assert reason == "degenerate"


def test_local_cloud_matches_per_keyframe_transform_and_reads_each_stored_scan_once():
    """The batched ``_join`` gives the per-keyframe se2 transform's points bit for bit, and the LRU of
    stored points makes the add_keyframe windows read each keyframe's store once."""
    from mmwave_slam.backend.keyframes import Keyframe
    from mmwave_slam.backend.loop_closure import LoopCloser
    from mmwave_slam.backend.loop_verify import downsample
    from mmwave_slam.frontend.geometry import se2, transform_xy

    rng = np.random.default_rng(3)
    cfg = LoopClosureConfig()
    scans = [rng.uniform(-4.0, 4.0, (80, 2)) for _ in range(20)]
    odom = np.cumsum(np.column_stack([np.full(20, 0.3), rng.normal(0, 0.05, 20), rng.normal(0, 0.1, 20)]), axis=0)
    reads: list[int] = []
    closer = LoopCloser(graph=None, config=cfg)
    closer.stored_xy = lambda key: reads.append(key) or scans[key]
    for key in range(20):
        kf = Keyframe(key, float(key), odom[key], travelled=0.3 * key)
        kf.xy = None                                   # released, as the pipeline does after delivery
        closer.add_keyframe(kf)
    assert sorted(reads) == list(range(20))            # each store read once across 20 windows of 7
    key = 15
    keys = range(key - cfg.submap_keyframes, key + 1)
    expected = downsample(np.concatenate([transform_xy(se2(relative_pose(odom[key], odom[k])), scans[k])
                                          for k in keys]), cfg.voxel_size)
    np.testing.assert_array_equal(closer.local_cloud(key, odometry=True), expected)
    closer.stored_xy = None                           # keyframe 0 left the LRU: no store -> clear error
    with pytest.raises(KeyError):
        closer.keyframe_xy(0)


def _room(rng):
    """An L-shaped room's walls (m) with 1 cm noise: constrained in x, y and yaw."""
    t = np.arange(0.0, 4.0, 0.05)
    walls = np.concatenate([np.column_stack([t, np.zeros_like(t)]), np.column_stack([np.zeros_like(t), t]),
                            np.column_stack([t, np.full_like(t, 2.5)]), np.column_stack([np.full_like(t, 4.0), t])])
    return walls + rng.normal(0.0, 0.01, walls.shape)


def test_gauss_newton_batched_starts_equal_single_starts():
    """Summing the normal equations per start (bincount over all starts' points) gives each start
    the result it gets alone, to rounding, also when some starts stop early (converged / no partners)."""
    from mmwave_slam.backend.loop_verify import _gauss_newton, _Target
    rng = np.random.default_rng(5)
    walls = _room(rng)
    cfg = LoopClosureConfig()
    target = _Target.build(walls, cfg)
    source = walls[::3] @ np.array([[np.cos(0.1), np.sin(0.1)], [-np.sin(0.1), np.cos(0.1)]]) + [0.2, -0.1]
    starts = np.array([[0.0, 0.0, 0.0], [-0.2, 0.1, -0.1], [0.3, 0.3, 0.2], [40.0, 40.0, 0.0], [-0.1, 0.05, -0.05]])
    batched = _gauss_newton(source, target, starts, cfg.max_iterations, cfg)
    single = np.array([_gauss_newton(source, target, s[None], cfg.max_iterations, cfg)[0] for s in starts])
    np.testing.assert_allclose(batched, single, atol=1e-12)
    np.testing.assert_array_equal(batched[3], starts[3])                # no partners: stays at its start
    aligned = (source - [0.2, -0.1]) @ np.array([[np.cos(0.1), -np.sin(0.1)], [np.sin(0.1), np.cos(0.1)]])
    assert np.abs(aligned - walls[::3]).max() < 1e-9                    # the test's inverse is right
    c, s = np.cos(batched[0, 2]), np.sin(batched[0, 2])
    moved = source @ np.array([[c, s], [-s, c]]) + batched[0, :2]
    assert np.median(np.linalg.norm(moved - walls[::3], axis=1)) < 0.02  # start 0 registered


def test_refine_ratio_skips_only_hopeless_starts():
    """A start whose coarse score is more than ``refine_ratio`` x the best is not refined (keeps its
    coarse result); with ``refine_ratio: null`` it is, and the close starts' results do not change."""
    from mmwave_slam.backend.loop_verify import _Target, register_starts
    rng = np.random.default_rng(6)
    walls = _room(rng)
    cfg = LoopClosureConfig(coarse_iterations=1, max_iterations=10, refine_starts=2)
    target = _Target.build(walls, cfg)
    source = walls[::3] + [0.05, 0.0]
    starts = np.array([[0.0, 0.0, 0.0], [-0.03, 0.02, 0.01], [1.3, -1.1, 0.5]])   # the last is far off
    kept = register_starts(source, target, starts, cfg)
    allr = register_starts(source, target, starts, cfg.model_copy(update={"refine_ratio": None}))
    coarse = register_starts(source, target, starts, cfg.model_copy(update={"max_iterations": 1}))
    assert kept[3][2] > cfg.refine_ratio * kept[3][:2].min()          # the far start is hopeless...
    np.testing.assert_array_equal(kept[0][2], coarse[0][2])             # ...so it keeps its coarse pose
    assert not np.array_equal(allr[0][2], coarse[0][2])                 # (refined without the ratio)
    np.testing.assert_array_equal(kept[0][:2], allr[0][:2])             # the close starts: the same


def test_place_database_grows_past_its_first_block():
    """Ring keys kept in a doubling array: a query over many entries returns what brute force does."""
    from mmwave_slam.backend.place_recognition import ring_key, scan_context
    rng = np.random.default_rng(7)
    db = PlaceDatabase(12, 36, 6.0)
    clouds = [rng.uniform(-5, 5, (rng.integers(50, 200), 2)) for _ in range(70)]
    for k, xy in enumerate(clouds):
        db.add(100 + k, xy)
    assert len(db) == 70
    query = clouds[41] + rng.normal(0, 0.01, clouds[41].shape)
    allowed = lambda keys: keys % 2 == 1                               # odd keys only
    found = db.query(query, allowed=allowed, prefilter=70, max_distance=1.0, limit=70)
    keys = [100 + k for k in range(70) if (100 + k) % 2 == 1]
    ring = np.array([ring_key(scan_context(clouds[k - 100], 12, 36, 6.0)) for k in keys])
    assert {m.key for m in found} == set(keys)
    assert found[0].key == 141 and found[0].distance < 0.1
    by_ring = db.query(query, allowed=allowed, prefilter=5, max_distance=1.0, limit=70)
    nearest = np.array(keys)[np.argsort(np.linalg.norm(ring - ring_key(scan_context(query, 12, 36, 6.0)), axis=1),
                                        kind="stable")[:5]]
    assert {m.key for m in by_ring} == set(nearest.tolist())
