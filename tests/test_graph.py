"""PoseGraph (iSAM2) and KeyframeSelector on synthetic trajectories with known truth."""

from __future__ import annotations

import numpy as np
import pytest

from mmwave_slam.backend.config import GraphConfig, KeyframeConfig, load_backend_config
from mmwave_slam.backend.g2o import edge_arrays, read_g2o
from mmwave_slam.backend.graph import PoseGraph, as_array
from mmwave_slam.backend.keyframes import KeyframeSelector
from mmwave_slam.backend.kinematics import compose_increments, relative_pose, wrap_angle

SIGMAS = np.array([0.02, 0.01, 0.01])  # m, m, rad per 0.5 m step


def square(side: float = 10.0, step: float = 0.5) -> np.ndarray:
    """True poses around a square (CCW), returning to the start: (N, 3)."""
    n = int(round(side / step))
    inc = np.tile([step, 0.0, 0.0], (4 * n, 1))
    inc[n - 1::n, 2] = np.pi / 2  # turn at the end of each side
    return compose_increments(inc)


def noisy_increments(truth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    true_inc = relative_pose(truth[:-1], truth[1:])
    return true_inc + rng.normal(0.0, SIGMAS, size=true_inc.shape)


def build(truth, meas, loop: bool, config: GraphConfig | None = None) -> tuple[PoseGraph, int | None]:
    graph = PoseGraph(config)
    cov = np.diag(SIGMAS ** 2)
    odom = compose_increments(meas)
    graph.add_pose(0, truth[0])
    graph.update()
    loop_id = None
    for k in range(1, len(truth)):
        graph.add_pose(k, odom[k])
        graph.add_between(k - 1, k, meas[k - 1], cov, "wheel")
        if loop and k == len(truth) - 1:
            z = relative_pose(truth[0], truth[k])  # a perfect loop measurement back to the start
            loop_id = graph.add_between(0, k, z, np.diag([0.02, 0.02, 0.01]) ** 2, "loop")
        graph.update(graph.config.loop_iterations if loop_id is not None else 0)
    return graph, loop_id


def end_error(graph: PoseGraph, truth: np.ndarray) -> float:
    return float(np.hypot(*(graph.poses()[-1, :2] - truth[-1, :2])))


@pytest.fixture(scope="module")
def square_case():
    truth = square()
    meas = noisy_increments(truth, np.random.default_rng(7))
    return truth, meas


def test_config_sections_load():
    cfg = load_backend_config()
    assert cfg.keyframes.min_distance == pytest.approx(0.2)
    assert cfg.graph.loop_kernel in ("huber", "cauchy")
    assert cfg.loop_closure.skip_keyframes >= 1


def test_one_true_loop_closes_the_square(square_case):
    truth, meas = square_case
    open_graph, _ = build(truth, meas, loop=False)
    closed, _ = build(truth, meas, loop=True)
    before, after = end_error(open_graph, truth), end_error(closed, truth)
    assert before > 0.3  # the noise gives real drift
    assert after * 5 < before, (before, after)
    # the latest pose after each update is the iSAM2 estimate of that key
    np.testing.assert_allclose(closed.latest, closed.poses()[-1], atol=1e-9)
    stats = closed.timing()
    assert stats["updates"] == len(truth) and 0 < stats["p50_ms"] <= stats["p99_ms"]


def test_isam2_equals_batch_lm(square_case):
    truth, meas = square_case
    graph, _ = build(truth, meas, loop=True, config=GraphConfig(relinearize_threshold=1e-5))
    graph.update(extra_iterations=5)
    result = graph.batch_optimize()
    batch = result.values
    assert result.method == "lm" and result.final_chi2 <= result.initial_chi2 + 1e-9
    ours = graph.poses()
    ref = np.array([as_array(batch.atPose2(k)) for k in graph.keys])
    np.testing.assert_allclose(ours[:, :2], ref[:, :2], atol=1e-6)
    np.testing.assert_allclose(wrap_angle(ours[:, 2] - ref[:, 2]), 0.0, atol=1e-6)


def test_remove_factor_returns_to_open_solution(square_case):
    truth, meas = square_case
    cfg = GraphConfig(relinearize_threshold=1e-5)
    open_graph, _ = build(truth, meas, loop=False, config=cfg)
    open_graph.update(extra_iterations=5)
    graph, loop_id = build(truth, meas, loop=True, config=cfg)
    assert end_error(graph, truth) < 0.1
    graph.remove_factor(loop_id)
    graph.update(extra_iterations=5)
    np.testing.assert_allclose(graph.poses(), open_graph.poses(), atol=1e-6)
    assert not graph.factors("loop")
    with pytest.raises(ValueError, match="no active factor"):
        graph.remove_factor(loop_id)


def test_replaced_factors_reuse_their_isam2_slots(square_case):
    """A fused edge is replaced per attached keyframe for hours: iSAM2's factor table must not keep a
    slot per replacement (gtsam's default ``findUnusedFactorSlots=False`` grows it without bound)."""
    truth, meas = square_case
    graph, loop_id = build(truth, meas, loop=True)
    slots = graph.isam.getFactorsUnsafe().size()
    z, cov = relative_pose(truth[0], truth[-1]), np.diag([0.02, 0.02, 0.01]) ** 2
    for _ in range(200):
        graph.remove_factor(loop_id)
        loop_id = graph.add_between(0, len(truth) - 1, z, cov, "loop")
        graph.update()
    assert graph.isam.getFactorsUnsafe().size() <= slots + 1       # one spare: added before the removal
    assert graph.isam.getFactorsUnsafe().nrFactors() == graph.factor_count == len(truth) + 1
    assert end_error(graph, truth) < 0.1


def test_marginal_covariance_grows_without_loop(square_case):
    truth, meas = square_case
    open_graph, _ = build(truth, meas, loop=False)
    closed, _ = build(truth, meas, loop=True)
    last = open_graph.keys[-1]
    a = open_graph.marginal_covariance(last, world=True)
    b = closed.marginal_covariance(last, world=True)
    assert np.trace(a[:2, :2]) > 10 * np.trace(b[:2, :2])
    np.testing.assert_allclose(a, a.T, atol=1e-12)
    # world-frame and local covariances have the same trace (a rotation)
    assert np.trace(a) == pytest.approx(np.trace(open_graph.marginal_covariance(last)))


def test_to_g2o_writes_gaussian_copy(square_case, tmp_path):
    truth, meas = square_case
    graph, loop_id = build(truth, meas, loop=True)
    path = tmp_path / "graph.g2o"
    graph.to_g2o(path)
    read, initial = read_g2o(path)
    edges = edge_arrays(read)
    assert len(edges.z) == len(truth)  # N - 1 odometry + 1 loop; the prior is not an edge
    assert initial.size() == len(truth)
    loop = graph.records[loop_id]
    np.testing.assert_allclose(edges.info[-1], np.linalg.inv(loop.covariance), rtol=1e-9)
    np.testing.assert_allclose(as_array(initial.atPose2(len(truth) - 1)), graph.poses()[-1], atol=1e-12)


def test_robust_loop_kernel_limits_a_wrong_loop(square_case):
    truth, meas = square_case
    graph, _ = build(truth, meas, loop=False)
    clean = graph.poses()
    k = len(truth) // 2
    wrong = relative_pose(truth[0], truth[k]) + np.array([3.0, -2.0, 0.5])
    fid = graph.add_between(0, k, wrong, np.diag([0.05, 0.05, 0.02]) ** 2, "loop")
    graph.update(extra_iterations=3)
    assert graph.records[fid].robust
    assert graph.factor_chi2(fid) > 100  # the kernel leaves the wrong loop unsatisfied
    graph.remove_factor(fid)
    graph.update(extra_iterations=3)
    assert np.max(np.hypot(*(graph.poses() - clean)[:, :2].T)) < 1e-3


def test_bad_input_is_refused():
    graph = PoseGraph()
    graph.add_pose(0, (0, 0, 0))
    with pytest.raises(ValueError, match="already"):
        graph.add_pose(0, (0, 0, 0))
    with pytest.raises(ValueError, match="never added"):
        graph.add_between(0, 1, (1, 0, 0), np.eye(3))
    graph.add_pose(1, (1, 0, 0))
    with pytest.raises(ValueError, match="positive definite"):
        graph.add_between(0, 1, (1, 0, 0), -np.eye(3), "loop")
    with pytest.raises(ValueError, match="finite"):
        graph.add_between(0, 1, (np.nan, 0, 0), np.eye(3))
    with pytest.raises(ValueError, match="kind"):
        graph.add_between(0, 1, (1, 0, 0), np.eye(3), "gps")
    with pytest.raises(ValueError, match="not been updated"):
        _ = graph.latest


def test_keyframe_selector_thresholds():
    sel = KeyframeSelector(KeyframeConfig(min_distance=0.2, min_rotation=0.2, max_interval=0.5))
    assert sel.offer(0.0, (0, 0, 0)) is not None
    assert sel.offer(0.1, (0.1, 0, 0)) is None           # too little motion
    assert sel.offer(0.2, (0.21, 0, 0)) is not None      # distance
    assert sel.offer(0.3, (0.21, 0, 0.25)) is not None   # rotation
    assert sel.offer(0.5, (0.21, 0, 0.25)) is None
    assert sel.offer(0.81, (0.21, 0, 0.25)) is not None  # time
    assert [k.key for k in sel.keyframes] == [0, 1, 2, 3] and sel.skipped == 2
    assert sel.keyframes[1].travelled == pytest.approx(0.21)
    with pytest.raises(ValueError, match="backwards"):
        sel.offer(0.7, (1, 0, 0))
    no_time = KeyframeSelector(KeyframeConfig(max_interval=None))
    no_time.offer(0.0, (0, 0, 0))
    assert no_time.offer(100.0, (0, 0, 0)) is None


def degenerate(graph, factor_id: int) -> None:
    """Give a queued between factor zero information in yaw (iSAM2: IndeterminateLinearSystem)."""
    import gtsam

    rec = graph.records[factor_id]
    noise = gtsam.noiseModel.Diagonal.Precisions(np.array([1.0, 1.0, 0.0]))
    rec.factor = gtsam.BetweenFactorPose2(*rec.keys, gtsam.Pose2(*rec.measured), noise)


def test_failed_update_is_rolled_back_and_the_graph_goes_on(square_case):
    """A new pose held only by a factor without yaw information makes iSAM2 raise
    IndeterminateLinearSystem: the update is undone (no half-added key), a queued loop removal is
    reinstated, and the next keyframe goes in."""
    from mmwave_slam.backend.graph import GraphUpdateError

    truth, meas = square_case
    n = 30
    graph, _ = build(truth[:n], meas[: n - 1], loop=False)
    loop_id = graph.add_between(0, n - 1, relative_pose(truth[0], truth[n - 1]), np.diag([0.05, 0.05, 0.02]) ** 2, "loop")
    graph.update(10)                                      # converged: the rollback re-solves to the same poses
    before, keys, latest, chi2 = graph.poses(), graph.keys, graph.latest, graph.factor_chi2(loop_id)
    graph.remove_factor(loop_id)                          # queued removal, undone by the rollback
    graph.add_pose(n, truth[n])
    graph.add_pose(n + 1, truth[n + 1])
    degenerate(graph, graph.add_between(n - 1, n, meas[n - 1], np.diag(SIGMAS ** 2), "wheel"))
    wheel = graph.add_between(n, n + 1, meas[n], np.diag(SIGMAS ** 2), "wheel")
    with pytest.raises(GraphUpdateError, match="Indeterminate") as info:
        graph.update()
    assert info.value.keys == (n, n + 1) and info.value.kinds == ("wheel", "wheel")
    assert graph.keys == keys and np.allclose(graph.poses(), before, atol=1e-5)
    assert np.allclose(graph.latest, latest, atol=1e-5)
    assert graph.records[loop_id].active and not graph.records[wheel].active
    assert sum(graph.update_failures.values()) == 1 and len(graph.failures) == 1
    assert graph.factor_chi2(loop_id) == pytest.approx(chi2, rel=1e-3)   # the rebuilt iSAM2 holds the loop
    # the same key again, now with its factor: accepted (was "key already exists" before the fix)
    graph.add_pose(n, compose_increments(meas[:n])[-1])
    graph.add_between(n - 1, n, meas[n - 1], np.diag(SIGMAS ** 2), "wheel")
    graph.update()
    graph.remove_factor(loop_id)                          # slots re-assigned by the rebuild are valid
    graph.update()
    assert graph.keys == keys + [n] and len(graph.poses()) == n + 1
    step = relative_pose(graph.poses()[n - 1], graph.poses()[n])
    assert np.allclose(step, meas[n - 1], atol=1e-3)
    assert not graph.records[loop_id].active and len(graph.factors("loop")) == 0


def test_online_backend_falls_back_to_the_wheel_factor(square_case, monkeypatch):
    """When a keyframe's update fails (here: forced once), the backend re-adds it on its wheel
    factor alone and stays usable."""
    from mmwave_slam.backend.graph import GraphUpdateError
    from mmwave_slam.backend.keyframes import Keyframe
    from mmwave_slam.backend.graph_backend import KeyframeInput, OnlineBackend

    truth, meas = square_case
    backend = OnlineBackend()
    graph = backend.graph
    real = graph.update
    calls = {"n": 0}

    def failing_once(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 4:                               # keyframe 3: a degenerate factor -> real failure
            degenerate(graph, graph._new_factors[0].id)
        return real(*args, **kwargs)

    monkeypatch.setattr(graph, "update", failing_once)
    odom = compose_increments(meas[:7])
    cov = np.diag(SIGMAS ** 2)
    for k in range(8):
        kf = Keyframe(k, float(k), odom[k], None, 0.0)
        item = KeyframeInput(kf) if k == 0 else KeyframeInput(kf, meas[k - 1], cov)
        backend.add(item, search_loops=False)
    assert backend.wheel_fallbacks == 1 and sum(graph.update_failures.values()) == 1
    assert graph.keys == list(range(8)) and len(graph.factors("wheel")) == 7
    assert np.allclose(graph.poses(), odom, atol=1e-3)
    assert GraphUpdateError.__mro__[1] is RuntimeError


def test_keyframe_whose_updates_both_fail_is_bridged(square_case, monkeypatch):
    """A keyframe whose update fails with its factors and again on its wheel factor alone enters on
    the weak bridge factor, so the next keyframes still connect (the full-Intel-as-radar failure)."""
    from mmwave_slam.backend.keyframes import Keyframe
    from mmwave_slam.backend.graph_backend import KeyframeInput, OnlineBackend

    truth, meas = square_case
    backend = OnlineBackend()
    graph = backend.graph
    real = graph.update
    calls = {"n": 0}

    def failing_twice(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] in (4, 5):                          # keyframe 3 and its wheel-only retry
            degenerate(graph, graph._new_factors[0].id)
        return real(*args, **kwargs)

    monkeypatch.setattr(graph, "update", failing_twice)
    odom = compose_increments(meas[:7])
    cov = np.diag(SIGMAS ** 2)
    for k in range(8):
        kf = Keyframe(k, float(k), odom[k], None, 0.0)
        item = KeyframeInput(kf) if k == 0 else KeyframeInput(kf, meas[k - 1], cov)
        backend.add(item, search_loops=False)
    assert backend.bridged == 1 and backend.wheel_fallbacks == 0
    assert sum(graph.update_failures.values()) == 2
    assert graph.keys == list(range(8)) and len(graph.factors("wheel")) == 7
    # the bridge is weak, but with nothing else pulling it the chain still follows the odometry
    assert np.allclose(graph.poses(), odom, atol=1e-3)


def test_refused_keyframe_leaves_nothing_queued_and_the_chain_goes_on(square_case):
    """A keyframe whose factor is refused (NaN covariance: ValueError) must not leave its pose queued
    without a factor: before the fix that pose entered with the next keyframe, every later update was
    indeterminate and the wheel-only retry raised 'pose k was never added' for each keyframe after."""
    from mmwave_slam.backend.keyframes import Keyframe
    from mmwave_slam.backend.graph_backend import KeyframeInput, OnlineBackend

    truth, meas = square_case
    backend = OnlineBackend()
    graph = backend.graph
    odom = compose_increments(meas[:9])
    cov = np.diag(SIGMAS ** 2)
    for k in range(10):
        kf = Keyframe(k, float(k), odom[k], None, 0.0)
        bad = np.full((3, 3), np.nan) if k == 4 else cov
        item = KeyframeInput(kf) if k == 0 else KeyframeInput(kf, meas[k - 1], bad)
        backend.add(item, search_loops=False)
        assert graph._new_factors == [] and graph._new_values.size() == 0   # nothing left queued
    assert backend.refused == {"ValueError": 1} and "keyframe 4" in backend.refused_messages[0]
    assert backend.bridged == 1 and sum(graph.update_failures.values()) == 0
    assert graph.keys == list(range(10)) and len(graph.factors("wheel")) == 9
    bridge = [r for r in graph.factors("wheel") if r.keys == (3, 4)]
    assert len(bridge) == 1 and np.allclose(np.sqrt(np.diag(bridge[0].covariance)), graph.config.bridge_sigmas)
    # the keyframes after the refused one keep their measured steps
    steps = relative_pose(graph.poses()[4:-1], graph.poses()[5:])
    np.testing.assert_allclose(steps, meas[4:9], atol=1e-3)


class _InterruptAfterUpdate:
    """iSAM2 proxy whose next update runs (the new key enters iSAM2) and then raises
    KeyboardInterrupt: an exception outside gtsam's errors, escaping a half-done update."""

    def __init__(self, isam):
        self.isam, self.armed = isam, True

    def update(self, *args):
        result = self.isam.update(*args)
        if self.armed:
            self.armed = False
            raise KeyboardInterrupt
        return result

    def __getattr__(self, name):
        return getattr(self.isam, name)


def test_any_exception_in_update_is_rolled_back_and_the_retry_is_consistent(square_case):
    """The reoptimize diagnostic's failure loop: an exception other than gtsam's escaped the update,
    the new key stayed in iSAM2 *and* in the queue, and every later update failed with "key already
    exists" (282 times on Intel). Now the update is undone, the exception re-raised unchanged, and the
    same key goes in on the retry."""
    truth, meas = square_case
    n = 20
    graph, _ = build(truth[:n], meas[: n - 1], loop=False)
    before, keys = graph.poses(), graph.keys
    graph.isam = _InterruptAfterUpdate(graph.isam)
    graph.add_pose(n, truth[n])
    graph.add_between(n - 1, n, meas[n - 1], np.diag(SIGMAS ** 2), "wheel")
    with pytest.raises(KeyboardInterrupt):
        graph.update()
    assert graph.keys == keys and graph._new_values.size() == 0 and graph._new_factors == []
    assert not graph.isam.getLinearizationPoint().exists(n)       # the rebuilt iSAM2 lacks the half-added key
    assert np.allclose(graph.poses(), before, atol=1e-6)
    assert sum(graph.update_failures.values()) == 1
    for k in (n, n + 1):                                           # the retry and the next keyframe go in
        graph.add_pose(k, compose_increments(meas[:k])[-1])
        graph.add_between(k - 1, k, meas[k - 1], np.diag(SIGMAS ** 2), "wheel")
        graph.update()
    assert graph.keys == keys + [n, n + 1] and len(graph.poses()) == n + 2
    np.testing.assert_allclose(relative_pose(graph.poses()[n - 1], graph.poses()[n]), meas[n - 1], atol=1e-3)


def _replacing_graph(truth, meas, chunk: int) -> tuple[PoseGraph, list[tuple]]:
    """The square's odometry plus, per pose, a loop to pose 0 that replaces the previous one (as the
    reduced graph fuses an edge per attached keyframe): most factors leave the graph again."""
    graph = PoseGraph(chunk=chunk)
    cov = np.diag(SIGMAS ** 2)
    odom = compose_increments(meas)
    added = []                                    # (id, kind, keys, measured) of every factor
    graph.add_pose(0, truth[0])
    added.append((0, "prior", (0,), np.asarray(truth[0], dtype=np.float64)))
    graph.update()
    loop = None
    for k in range(1, 60):
        graph.add_pose(k, odom[k])
        added.append((graph.add_between(k - 1, k, meas[k - 1], cov, "wheel"), "wheel", (k - 1, k), meas[k - 1]))
        if k % 3 == 0:
            if loop is not None:
                graph.remove_factor(loop)
            z = relative_pose(odom[0], odom[k])
            loop = graph.add_between(0, k, z, np.diag([0.05, 0.05, 0.02]) ** 2, "loop")
            added.append((loop, "loop", (0, k), z))
        graph.update()
    return graph, added


def test_factor_records_and_update_times_spill_and_read_back_exactly(square_case):
    """With 4-row chunks the graph's factor rows, update times and initial guesses live mostly in
    scratch files: every factor id still reads back (bit for bit), only factors in the graph keep
    their objects, and the estimate, factors and g2o equal the in-RAM graph's bit for bit."""
    truth, meas = square_case
    small, added = _replacing_graph(truth, meas, chunk=4)
    big, _ = _replacing_graph(truth, meas, chunk=4096)
    assert small._update_s.ram_base > 0 and small._log._rows.ram_base > 0 and small._initial.ram_base > 0
    assert len(small.records) == len(added) == len(big.records)
    for (fid, kind, keys, z), rec, ref in zip(added, small.records, big.records):
        assert rec.id == fid and rec.kind == kind and rec.keys == keys and np.array_equal(rec.measured, z)
        assert np.array_equal(rec.covariance, ref.covariance) and rec.robust == ref.robust
        assert rec.active == ref.active and (rec.factor is None) == (not rec.active)
    assert small.records[-1] is small._log.live[len(added) - 1]            # a live record is the object
    assert len(small._log.live) == len(small.factors()) == 1 + 59 + 1      # prior, wheels, the newest loop
    assert np.array_equal(np.asarray(small.update_seconds).shape, (60,))
    assert list(small.update_seconds) == np.asarray(small.update_seconds).tolist()
    assert small.update_seconds[-1] == np.asarray(small.update_seconds)[-1]
    assert small.timing()["updates"] == 60
    assert np.array_equal(small.poses(), big.poses()) and small.keys == big.keys == list(range(60))
    assert [(r.id, r.kind, r.keys) for r in small.factors()] == [(r.id, r.kind, r.keys) for r in big.factors()]
    first_loop = next(a[0] for a in added if a[1] == "loop")                # replaced long ago
    with pytest.raises(ValueError, match="no active factor"):
        small.remove_factor(first_loop)
    with pytest.raises(ValueError, match="not in the graph"):
        small.factor_chi2(first_loop)


def test_rollback_rebuilds_from_spilled_initial_guesses(square_case, monkeypatch):
    """A rollback whose linearization point cannot be read falls back to the initial guesses, read
    from the spilled rows: the rebuilt graph equals the one before the failed update."""
    truth, meas = square_case
    graph, _ = _replacing_graph(truth, meas, chunk=4)
    before, n = graph.poses(), len(graph.keys)
    graph.add_pose(n, truth[n])
    degenerate(graph, graph.add_between(n - 1, n, meas[n - 1], np.diag(SIGMAS ** 2), "wheel"))
    monkeypatch.setattr(type(graph.isam), "getLinearizationPoint", lambda self: (_ for _ in ()).throw(RuntimeError("x")))
    from mmwave_slam.backend.graph import GraphUpdateError

    with pytest.raises(GraphUpdateError):
        graph.update()
    assert graph.keys == list(range(n)) and not graph.has_key(n)
    assert np.max(np.abs(graph.poses() - before)) < 1e-3


def test_keyframe_selector_spills_old_keyframes_and_reads_them_back():
    """With 2-row chunks the selector keeps only rows: old keyframes come back with the same key,
    time, odometry pose and path length (bit for bit), the newest is the object offer returned."""
    rng = np.random.default_rng(3)
    sel = KeyframeSelector(KeyframeConfig(min_distance=0.2, min_rotation=0.2, max_interval=0.5), chunk=2)
    admitted, pose, t = [], np.zeros(3), 0.0
    for _ in range(200):
        t += float(rng.uniform(0.05, 0.3))
        pose = pose + rng.normal(0.0, [0.1, 0.1, 0.05])
        kf = sel.offer(t, pose)
        if kf is not None:
            admitted.append((kf.key, kf.t, kf.odom.copy(), kf.travelled))
            last = kf
    assert sel._rows.ram_base > 0 and len(sel.keyframes) == len(admitted) > 20
    assert sel.keyframes[-1] is last and sel.keyframes[len(admitted) - 1] is last
    for (key, tk, odom, travelled), kf, again in zip(admitted, sel.keyframes, sel.keyframes[:]):
        assert kf.key == key and kf.t == tk and np.array_equal(kf.odom, odom) and kf.travelled == travelled
        assert again.key == key and np.array_equal(again.odom, odom)
    assert sel.keyframes[0].scan is None and sel.keyframes[0].xy is None
    with pytest.raises(IndexError):
        sel.keyframes[len(admitted)]
