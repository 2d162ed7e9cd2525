"""Reduced pose graph (backend/reduced_graph.py): node reuse on a synthetic room driven round a
circle three times, edge fusion and inversion algebra, and the pipeline end to end."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from mmwave_slam.backend.config import BackendConfig, ReducedGraphConfig, load_backend_config
from mmwave_slam.backend.keyframes import Keyframe
from mmwave_slam.backend.kinematics import relative_pose, wrap_angle
from mmwave_slam.backend.graph_backend import GraphBackend, KeyframeInput
from mmwave_slam.backend.reduced_graph import PairFactors, fuse, invert
from mmwave_slam.frontend.icp import compose
from mmwave_slam.frontend.scan import MergedScan

LAP = 63          # keyframes per lap: a 2 m circle at 0.2 m spacing


def _room(rng: np.random.Generator) -> np.ndarray:
    """Wall points (M, 2) of a 12 x 9 m room with three boxes (no symmetry), every 5 cm."""
    segs = [((-6, -4.5), (6, -4.5)), ((6, -4.5), (6, 4.5)), ((6, 4.5), (-6, 4.5)), ((-6, 4.5), (-6, -4.5)),
            ((-1, -1), (0.5, -1)), ((0.5, -1), (0.5, 0.2)), ((2, 1.5), (2.8, 2.6)), ((-4, 2), (-3.2, 2))]
    pts = []
    for (x0, y0), (x1, y1) in segs:
        n = int(np.hypot(x1 - x0, y1 - y0) / 0.05) + 1
        a = np.linspace(0, 1, n)[:, None]
        pts.append(np.array([x0, y0]) * (1 - a) + np.array([x1, y1]) * a)
    return np.concatenate(pts) + rng.normal(0, 0.005, (sum(len(p) for p in pts), 2))


def _scan(world: np.ndarray, pose: np.ndarray, t: float, rng) -> MergedScan:
    local = relative_pose(pose, np.column_stack([world, np.zeros(len(world))]))[:, :2]
    keep = np.hypot(local[:, 0], local[:, 1]) < 6.0
    keep &= rng.random(len(local)) < 0.25                     # a sparse, radar-like sample
    xy = local[keep] + rng.normal(0, 0.01, (keep.sum(), 2))
    n = len(xy)
    return MergedScan(t, np.column_stack([xy, np.zeros(n)]), np.zeros((n, 3)), np.zeros(n, dtype=int),
                      np.full(n, np.nan), np.full(n, np.nan))


def _laps(laps: int, seed: int = 4, yaw_bias: float = 0.0) -> tuple[list[KeyframeInput], np.ndarray]:
    """Keyframes round a 2 m circle (centre (1.5, -1)) with noisy wheel increments (each turned by
    ``yaw_bias`` rad more than the truth: heading drift); true poses."""
    rng = np.random.default_rng(seed)
    world = _room(rng)
    ang = np.arange(laps * LAP + 1) * (2 * np.pi / LAP)
    truth = np.column_stack([1.5 + 2 * np.sin(ang), -1 - 2 * np.cos(ang), wrap_angle(ang)])
    sigma = np.array([0.005, 0.005, 0.002])
    items, odom, travelled = [], truth[0].copy(), 0.0
    for k, pose in enumerate(truth):
        if k == 0:
            items.append(KeyframeInput(Keyframe(0, 0.0, odom.copy(), _scan(world, pose, 0.0, rng))))
            continue
        delta = relative_pose(truth[k - 1], pose) + rng.normal(0, sigma) + np.array([0.0, 0.0, yaw_bias])
        odom, travelled = compose(odom, delta), travelled + float(np.hypot(*delta[:2]))
        kf = Keyframe(k, 0.5 * k, odom.copy(), _scan(world, pose, 0.5 * k, rng), travelled)
        items.append(KeyframeInput(kf, delta, np.diag(np.square(sigma * 2))))
    return items, truth


def _backend(reduced: bool, refuse_implausible: bool = False) -> GraphBackend:
    cfg = load_backend_config()
    rg = cfg.reduced_graph.model_copy(update={"enabled": reduced, "full_graph_nodes": 0,    # from the first keyframe
                                              "refuse_implausible": refuse_implausible})
    return GraphBackend(cfg.model_copy(update={"reduced_graph": rg}))


def _drive(backend: GraphBackend, items) -> list[tuple[int, int]]:
    """Feed every keyframe; (graph nodes, active factors) after each lap."""
    backend.set_scan_source(lambda key: items[key].keyframe.xy)
    out = []
    for item in items:
        backend.update(item, SimpleNamespace(index=item.keyframe.key, t=item.keyframe.t))
        if item.keyframe.key % LAP == 0 and item.keyframe.key:
            out.append((len(backend.graph.keys), len(backend.graph.factors())))
    return out


@pytest.fixture(scope="module")
def three_laps():
    items, truth = _laps(3)
    backend = _backend(True)
    return backend, _drive(backend, items), truth


def test_nodes_stop_growing_after_the_first_lap(three_laps):
    backend, per_lap, _ = three_laps
    (n1, f1), (n2, f2), (n3, f3) = per_lap
    assert LAP - 5 <= n1 <= LAP + 1                     # lap 1 is new ground: one node per keyframe
    assert n3 - n1 <= 0.15 * n1, per_lap                # laps 2 and 3 reuse them (a few new nodes allowed)
    # lap 2 adds one fused-odometry edge per node pair (next to lap 1's wheel factor); lap 3 only fuses
    assert f2 - f1 <= 1.1 * n1 and f3 - f2 <= 0.05 * f2, per_lap
    red = backend.reduced
    assert red.outcomes["attached"] >= 1.6 * LAP        # most of laps 2-3 attached
    assert red.outcomes["fused"] > 0.5 * LAP            # the same node pairs met again: edges fused
    assert red.outcomes["node"] + red.outcomes["attached"] == 3 * LAP + 1


def test_keyframe_poses_read_one_by_one_equal_the_full_estimate(three_laps):
    """GraphBackend.keyframe_poses (the ICP local map's feed, backend/pipeline.py) on the reduced graph:
    a keyframe's node pose composed with its offset, as in poses()."""
    backend = three_laps[0]
    poses = backend.poses()
    keys = [0, 5, len(poses) // 2, len(poses) - 1]
    np.testing.assert_allclose(backend.keyframe_poses(keys), np.array([poses[k] for k in keys]), atol=1e-9)
    full = _backend(False)
    _drive(full, _laps(1)[0][:20])
    np.testing.assert_allclose(full.keyframe_poses([3, 19]), np.array([full.poses()[k] for k in (3, 19)]), atol=1e-9)


def test_attached_keyframes_have_true_poses(three_laps):
    backend, _, truth = three_laps
    poses = backend.poses()
    assert sorted(poses) == list(range(len(truth)))     # a pose for every keyframe, node or attached
    est = np.array([poses[k] for k in range(len(truth))])
    err = np.hypot(*(est[:, :2] - truth[:, :2]).T)      # gauge: keyframe 0 at its true pose
    red = backend.reduced
    attached = [k for k in range(len(truth)) if red.node_keyframe[red.place_of(k)[0]] != k]
    assert len(attached) >= 1.6 * LAP
    later = err[LAP:]
    assert np.sqrt(np.mean(later ** 2)) < 0.05 and later.max() < 0.12, (np.sqrt(np.mean(later ** 2)), later.max())
    for k in attached[::20]:                            # an attached keyframe's pose follows its node's estimate
        node, offset = red.place_of(k)
        np.testing.assert_allclose(poses[k], compose(backend.graph.pose(node), offset), atol=1e-9)
        assert np.hypot(*offset[:2]) <= backend.config.reduced_graph.merge_distance + 0.1


def test_without_the_reduced_graph_every_keyframe_is_a_node():
    items, _ = _laps(2, seed=5)
    per_lap = _drive(_backend(False), items)
    assert [n for n, _ in per_lap] == [LAP + 1, 2 * LAP + 1]


def _budget_backend(nodes: int) -> GraphBackend:
    cfg = load_backend_config()
    rg = cfg.reduced_graph.model_copy(update={"enabled": True, "full_graph_nodes": nodes})
    return GraphBackend(cfg.model_copy(update={"reduced_graph": rg}))


def test_budget_keeps_the_full_graph_until_it_is_full():
    """full_graph_nodes N: the full graph's exact poses until N nodes, then keyframes attach (lap 3
    adds nearly no node); a budget the run never reaches is the full graph itself."""
    items, truth = _laps(3, seed=6)
    budget = LAP + 20
    full, small, big = _backend(False), _budget_backend(budget), _budget_backend(10 * LAP)
    for b in (full, small, big):
        b.set_scan_source(lambda key: items[key].keyframe.xy)
    nodes = []
    for item in items:
        cand = SimpleNamespace(index=item.keyframe.key, t=item.keyframe.t)
        ups = [b.update(item, cand) for b in (full, small, big)]
        np.testing.assert_array_equal(ups[0].pose, ups[2].pose)           # never switched: the same numbers
        if item.keyframe.key < budget:
            np.testing.assert_array_equal(ups[0].pose, ups[1].pose)       # before the switch: identical
            assert small.reduced is None
        nodes.append(ups[1].graph_nodes)
    assert big.reduced is None and len(big.graph.keys) == 3 * LAP + 1
    red = small.reduced
    assert red is not None and red.outcomes["adopted"] == budget and not small.switch_refused
    assert red.outcomes["attached"] >= 0.8 * LAP, red.outcomes            # most of lap 3 attached
    assert nodes[-1] - nodes[2 * LAP] <= 0.15 * LAP, nodes[-1]            # lap 3: (nearly) no new node
    poses = small.poses()
    est = np.array([poses[k] for k in range(len(truth))])
    err = np.hypot(*(est[:, :2] - truth[:, :2]).T)
    assert np.sqrt(np.mean(err[budget:] ** 2)) < 0.05, np.sqrt(np.mean(err[budget:] ** 2))
    for k in range(budget):                                               # adopted nodes: keyframe k = node k
        assert red.place_of(k)[0] == k and not red.place_of(k)[1].any()


def test_fuse_and_invert():
    z, c = np.array([0.5, -0.2, 0.3]), np.diag([0.01, 0.04, 0.001])
    zf, cf, chi2 = fuse(z, c, z, c)
    np.testing.assert_allclose(zf, z, atol=1e-12)
    np.testing.assert_allclose(cf, c / 2, atol=1e-12)
    assert chi2 == pytest.approx(0.0, abs=1e-12)
    z2 = z + np.array([0.02, 0.0, 0.0])                 # information-weighted: 4x the variance, 1/5 of the pull
    zf, _, chi2 = fuse(z, c, z2, c * 4)
    np.testing.assert_allclose(zf, z + np.array([0.004, 0.0, 0.0]), atol=2e-4)
    assert chi2 == pytest.approx(0.02 ** 2 / (5 * 0.01), rel=0.05)
    zi, ci = invert(*invert(z, c))
    np.testing.assert_allclose(zi, z, atol=1e-12)
    np.testing.assert_allclose(ci, c, atol=1e-12)
    rng = np.random.default_rng(0)                      # Monte Carlo check of the inverse's covariance
    samples = z + rng.multivariate_normal(np.zeros(3), c * 0.01, 20000)
    inv = np.array([invert(s, c)[0] for s in samples])
    np.testing.assert_allclose(np.cov(inv.T), invert(z, c * 0.01)[1], rtol=0.05, atol=2e-6)


def _drive_refusing(backend: GraphBackend, items, refuse, correction: float = 0.0) -> dict[int, tuple[int, np.ndarray]]:
    """Feed every keyframe with the attachment registration refused ("ambiguous"; or, ``correction``
    > 0, accepted that many m off the prediction along the node's x: a false registration, as the
    corridor's ~1 m aliasing) for the keys in ``refuse``; returns, for each refused key, the previous
    keyframe's node and its offset composed with the odometry step (the chain's prediction)."""
    from mmwave_slam.backend.candidates import compose_with_covariance

    backend.set_scan_source(lambda key: items[key].keyframe.xy)
    current, expected = {"key": -1}, {}
    loops = backend.loops
    register_to = loops.register_to

    def register(b, query, guess):
        out = register_to(b, query, guess)
        if current["key"] not in refuse:
            return out
        if not correction:
            return ("ambiguous", *out[1:])
        cov = out[2] if out[2] is not None else np.diag([0.05, 0.05, 0.02]) ** 2
        return "accepted", guess + np.array([correction, 0.0, 0.0]), cov, *out[3:]

    loops.register_to = register
    for item in items:
        key = current["key"] = item.keyframe.key
        red = backend.reduced
        if key in refuse and red is not None:
            a, d = red.place_of(key - 1)
            delta, _ = compose_with_covariance(d, red._offset_cov, *red._step(item))
            expected[key] = (a, delta)
        backend.update(item, SimpleNamespace(index=key, t=item.keyframe.t))
    return expected


def test_a_refused_keyframe_in_mapped_ground_stays_on_the_odometry_chain(monkeypatch):
    """Lap 2 with three keyframes' registrations refused (0.6 m of travel, inside chain_distance): each
    is placed on the previous keyframe's node with the composed odometry offset (no new node); its pose
    is node (+) offset; lap 1 (unmapped ground) made a node per keyframe all the same. Places in chunks
    of 4: the checked keyframes' places are read back from the scratch file."""
    from mmwave_slam.backend import reduced_graph

    monkeypatch.setattr(reduced_graph, "PLACE_CHUNK", 4)
    items, truth = _laps(2, seed=7)
    items = items[:LAP + 25]
    backend = _backend(True)
    refuse = {LAP + 10, LAP + 11, LAP + 12}
    expected = _drive_refusing(backend, items, refuse)
    red = backend.reduced
    assert red.outcomes["chained"] == 3 and red.outcomes["refused_ambiguous"] == 3, red.outcomes
    assert all(red.node_keyframe[red.place_of(k)[0]] == k for k in range(LAP - 3))   # lap 1: nodes
    poses = backend.poses()
    for key in sorted(refuse):
        node, offset = red.place_of(key)
        assert node == expected[key][0] and red.node_keyframe[node] != key
        np.testing.assert_allclose(offset[:2], expected[key][1][:2], atol=1e-12)
        assert wrap_angle(offset[2] - expected[key][1][2]) == pytest.approx(0.0, abs=1e-12)
        np.testing.assert_allclose(poses[key], compose(backend.graph.pose(node), offset), atol=1e-9)
        assert np.hypot(*(poses[key][:2] - truth[key][:2])) < 0.05
    assert red.nodes <= LAP + 5
    assert red._places.ram_base > max(refuse) and len(poses) == len(items)   # spilled, still every pose


def test_the_chain_ends_after_chain_distance_and_is_off_at_zero():
    """Every registration of lap 2 refused: the chain makes a node once it has run chain_distance
    (1 m: ~13 on a 12.6 m lap instead of one per keyframe); chain_distance 0 makes every refused
    keyframe a node (the rule before the chain). Every registration of lap 2 accepted 1 m off the
    prediction: more than the graph's uncertainty allows (refused_implausible), chained the same way;
    0.2 m off: within it (a loop still to close: refused_correction), mostly nodes (measured 47)."""
    items, _ = _laps(2, seed=8)
    refuse = set(range(LAP + 1, 2 * LAP + 1))
    nodes, outcomes = {}, {}
    for dist, correction in ((1.0, 0.0), (0.0, 0.0), (1.0, 1.0), (1.0, 0.2)):
        backend = _backend(True, refuse_implausible=True)
        rg = backend.config.reduced_graph.model_copy(update={"chain_distance": dist})
        backend.reduced.config = rg
        _drive_refusing(backend, items, refuse, correction)
        red = backend.reduced
        nodes[dist, correction] = (sum(k > LAP for k in red.node_keyframe), red.outcomes["chained"])
        outcomes[correction] = red.outcomes
    (n_chain, chained), (n_off, chained_off), (n_alias, chained_alias), (n_corr, _) = nodes.values()
    assert 8 <= n_chain <= 16 and chained >= LAP - 16, nodes
    assert chained_off == 0 and n_off >= LAP - 5, nodes
    assert 8 <= n_alias <= 16 and chained_alias >= LAP - 16, nodes
    assert outcomes[1.0]["refused_implausible"] >= LAP - 5 and not outcomes[1.0]["refused_correction"], outcomes
    assert n_corr >= 0.6 * LAP and outcomes[0.2]["refused_correction"] >= 0.6 * LAP, (nodes, outcomes)


def test_a_repeated_drive_with_aliased_registrations_adds_no_node_after_the_first_lap():
    """Three laps with heading drift (1.5 mrad per keyframe; the loop closer closes lap 1) and every
    fourth registration of laps 2 and 3 accepted 1 m off along the node's x (the corridor's aliasing
    measured on the 30-minute run; the graph, closed, is far surer of those places than 1 m): with
    ``refuse_implausible`` (off by default, where each becomes a node) those keyframes stay on the odometry chain, the next one attaches again, so the node count after lap 3 is
    the one after lap 1 (the rule before made each of the 32 a node); the poses follow the truth."""
    items, truth = _laps(3, seed=4, yaw_bias=0.0015)
    alias = set(range(LAP + 2, 3 * LAP + 1, 4))
    default = _backend(True)                       # refuse_implausible off (the default): each alias a node
    _drive_refusing(default, items, alias, correction=1.0)
    assert default.reduced.outcomes["refused_correction"] == len(alias) and "refused_implausible" not in default.reduced.outcomes
    assert sum(k > LAP for k in default.reduced.node_keyframe) >= len(alias) - 2
    backend = _backend(True, refuse_implausible=True)
    _drive_refusing(backend, items, alias, correction=1.0)
    red = backend.reduced
    assert red.outcomes["refused_implausible"] == len(alias) and red.outcomes["chained"] >= len(alias) - 2, red.outcomes
    assert sum(k > LAP for k in red.node_keyframe) <= 2, red.outcomes      # measured 0 (62 nodes, all lap 1)
    poses = backend.poses()
    err = np.hypot(*(np.array([poses[k] for k in range(len(truth))])[:, :2] - truth[:, :2]).T)
    assert np.sqrt(np.mean(err[LAP:] ** 2)) < 0.05, np.sqrt(np.mean(err[LAP:] ** 2))


def test_a_false_large_registration_does_not_move_the_graph():
    """Three keyframes of lap 2 registered 1 m off (accepted by the verification: an alias): refused as
    implausible, they stay on the odometry chain (offset = the composed odometry), no node, no factor, no loop; every node
    ends within 5 mm of where it ends without the false registrations."""
    items, _ = _laps(2, seed=7)
    items = items[:LAP + 30]
    clean, false = _backend(True, refuse_implausible=True), _backend(True, refuse_implausible=True)
    _drive_refusing(clean, items, set())
    refuse = {LAP + 10, LAP + 11, LAP + 12}
    expected = _drive_refusing(false, items, refuse, correction=1.0)
    red = false.reduced
    assert red.outcomes["refused_implausible"] == 3 and red.outcomes["chained"] == 3, red.outcomes
    assert red.nodes == clean.reduced.nodes
    assert [f.keys for f in false.graph.factors("loop")] == [f.keys for f in clean.graph.factors("loop")]
    for key in sorted(refuse):
        node, offset = red.place_of(key)
        assert node == expected[key][0] and red.node_keyframe[node] != key
        np.testing.assert_allclose(offset[:2], expected[key][1][:2], atol=1e-12)
    np.testing.assert_allclose(false.graph.poses(), clean.graph.poses(), atol=5e-3)


def test_pair_factors_store_exact_values():
    pairs, rng = PairFactors(), np.random.default_rng(3)
    z, c = rng.normal(size=3), rng.normal(size=(3, 3))
    pairs.put(2, 7, 41, z, c)
    pairs.put(0, 2 ** 32 - 1, 5, -z, c.T)
    assert pairs.get(7, 2) is None and pairs.get(2, 8) is None and len(pairs) == 2
    fid, z2, c2 = pairs.get(2, 7)
    assert fid == 41 and np.array_equal(z2, z) and np.array_equal(c2, c)
    pairs.put(2, 7, 42, z * 2, c * 2)                   # replaced in place
    fid, z2, c2 = pairs.get(2, 7)
    assert fid == 42 and np.array_equal(z2, z * 2) and np.array_equal(c2, c * 2) and len(pairs) == 2
    assert np.array_equal(pairs.get(0, 2 ** 32 - 1)[1], -z)
    for bad in ((3, 3, z, c), (4, 2, z, c), (1, 2, z[:2], c), (1, 2, z, c[:2])):
        with pytest.raises(ValueError, match="pair"):
            pairs.put(bad[0], bad[1], 0, bad[2], bad[3])


def test_merge_range_must_be_below_keyframe_spacing():
    with pytest.raises(ValueError, match="recent_merge_distance"):
        BackendConfig(reduced_graph=ReducedGraphConfig(enabled=True, recent_merge_distance=0.25))



def _room_bag(tmp_path):
    """70 s in lab_room, a 12 m rectangle driven three times (bag path)."""
    from mmwave_slam.configs.robot import load_robot
    from mmwave_slam.io.bags import write_bag
    from mmwave_slam.sim.simulator import simulate
    from mmwave_slam.sim.world import load_world

    robot, world = load_robot("thesis_3radar"), load_world("lab_room")
    lap = [[5.5, 1.2], [5.5, 3.0], [1.2, 3.0], [1.2, 1.2]]
    world = dataclasses.replace(world, routes={"default": np.array([[1.2, 1.2]] + lap * 3, dtype=float)})
    sim = simulate(world, robot, 70.0, seed=2)
    bag = tmp_path / "room70.mcap"
    write_bag(bag, sim.events, robot, {"world": "lab_room", "seed": 2, "duration_s": 70.0})
    return bag


@pytest.fixture(scope="module")
def room_bag(tmp_path_factory):
    return _room_bag(tmp_path_factory.mktemp("room"))


def _configs():
    from mmwave_slam.eval.slam_config import load_slam_config

    loaded = load_slam_config()

    def graph(**kw):
        return dataclasses.replace(loaded, backend=loaded.backend.model_copy(update={
            "reduced_graph": loaded.backend.reduced_graph.model_copy(update=kw)}))

    base, reduced = graph(enabled=False), graph(enabled=True, full_graph_nodes=0)
    reduced = dataclasses.replace(reduced, pipeline=reduced.pipeline.model_copy(update={"keyframe_worker": "thread"}))
    lag0 = dataclasses.replace(reduced, pipeline=reduced.pipeline.model_copy(update={"keyframe_lag": 0}))
    return {"full": base, "reduced": reduced, "lag0": lag0, "budget": graph(enabled=True, full_graph_nodes=60)}


def _rows(path) -> list[str]:
    return [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]


def test_pipeline_end_to_end_on_a_room_driven_round_three_times(tmp_path, room_bag):
    """With the reduced graph the room run writes every output of the contract: a pose per keyframe
    and per scan, graph.g2o with the nodes only; accurate (the full graph measured 0.025 m)."""
    from mmwave_slam.eval.run import run_log

    red = run_log(room_bag, tmp_path / "reduced", config=_configs()["reduced"], progress=False)
    assert red["keyframes"] > 120
    assert red["graph"]["nodes"] < 0.8 * red["keyframes"]                  # measured 69 of 134 (83 unchained)
    outcomes = red["graph"]["reduced_graph"]
    assert outcomes["attached"] + outcomes["chained"] == red["keyframes"] - red["graph"]["nodes"]
    out = tmp_path / "reduced"
    assert len(_rows(out / "trajectory.tum")) == red["keyframes"]
    assert len(_rows(out / "trajectory_scans.tum")) == red["merged_frames"]
    assert sum(ln.startswith("VERTEX_SE2") for ln in _rows(out / "graph.g2o")) == red["graph"]["nodes"]
    assert red["accuracy"]["slam_keyframes"]["ate_rmse_m"] < 0.045          # measured 0.030 m
    assert red["map"]["f1"] > 0.37                                          # measured 0.391 (full graph 0.384)


def test_pipeline_budget_switch_on_the_room(tmp_path, room_bag):
    """full_graph_nodes 60: the full graph for the first 60 keyframes (~1.3 laps), then the reduced graph
    takes over; every output of the contract still has a pose per keyframe."""
    from mmwave_slam.eval.run import run_log

    bud = run_log(room_bag, tmp_path / "budget", config=_configs()["budget"], progress=False)
    outcomes = bud["graph"]["reduced_graph"]
    assert outcomes["adopted"] == 60 and outcomes["attached"] > 20, outcomes
    assert bud["keyframes"] > 120 and 60 < bud["graph"]["nodes"] < bud["keyframes"]
    assert len(_rows(tmp_path / "budget" / "trajectory.tum")) == bud["keyframes"]
    # measured 0.048 m (budget 45 = one lap: 0.030 as from the first keyframe; 90: 0.043; full graph 0.025):
    # a switch in the middle of a revisit costs accuracy here (docs/backend.md "Reduced pose graph")
    assert bud["accuracy"]["slam_keyframes"]["ate_rmse_m"] < 0.06


def test_reduced_graph_accuracy_bound_and_worker_bytes(tmp_path, room_bag):
    """The room run with the full graph, the reduced graph (worker thread, lag 3) and the reduced graph at lag 0:
    accuracy within the reduced graph's documented cost (< 2x the full graph's ATE), and the worker
    writes the same bytes as the synchronous run."""
    from mmwave_slam.eval.run import run_log

    m = {name: run_log(room_bag, tmp_path / name, config=cfg, progress=False) for name, cfg in _configs().items()
         if name != "budget"}
    full, red = m["full"], m["reduced"]
    assert red["keyframes"] == full["keyframes"] and full["graph"]["nodes"] == full["keyframes"]
    assert full["graph"]["reduced_graph"] is None
    assert len(_rows(tmp_path / "reduced" / "trajectory_scans.tum")) == len(_rows(tmp_path / "full" / "trajectory_scans.tum"))
    ate = {k: v["accuracy"]["slam_keyframes"]["ate_rmse_m"] for k, v in m.items()}
    # measured: full 0.025 / reduced 0.031 m before the wheel-seeded Doppler solve, 0.024 / 0.039 m after it
    # (the reduced graph's attachments are as sensitive to the input as loops are); the 30-minute run costs the
    # reduced graph ~2x the full graph's ATE (docs/performance.md "Reduced pose graph"), so 2x is the bound
    assert ate["reduced"] < min(2.0 * ate["full"], 0.05), ate
    assert red["map"]["f1"] > full["map"]["f1"] - 0.03
    for name in ("trajectory.tum", "graph.g2o", "trajectory_scans.tum", "map.pgm"):
        assert (tmp_path / "reduced" / name).read_bytes() == (tmp_path / "lag0" / name).read_bytes(), name


def test_profiles_budget():
    """slam.yaml: the reduced graph after a 1000-node full graph; the CARMEN radar and lidar profiles keep
    the full graph (configs/*.yaml, docs/performance.md "Bounded memory")."""
    from mmwave_slam.configs import CONFIG_DIR
    from mmwave_slam.eval.slam_config import load_slam_config

    rg = load_slam_config().backend.reduced_graph
    assert rg.enabled and rg.full_graph_nodes == 1000
    for name in ("slam_carmen_radar.yaml", "slam_lidar.yaml"):
        other = load_slam_config(CONFIG_DIR / name).backend.reduced_graph
        assert not other.enabled and other.full_graph_nodes == 1000
