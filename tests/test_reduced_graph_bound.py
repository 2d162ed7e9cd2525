"""Reduced pose graph (backend/reduced_graph.py) on a route that only repeats: after the full-graph
budget the node count stays flat through aliased registrations and offset slips (second opinions,
re-anchoring), on the synthetic room of tests/test_reduced_graph.py driven round a 2 m circle."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from mmwave_slam.backend.config import load_backend_config
from mmwave_slam.backend.graph_backend import GraphBackend
from mmwave_slam.frontend.icp import compose

from test_reduced_graph import LAP, _laps

BUDGET = 2 * LAP + 1      # laps 1-2 are the full graph: two passes of nodes everywhere, closed by loops
LAPS = 5


def _backend(**rg) -> GraphBackend:
    cfg = load_backend_config()
    rg = cfg.reduced_graph.model_copy(update={"enabled": True, "full_graph_nodes": BUDGET, **rg})
    return GraphBackend(cfg.model_copy(update={"reduced_graph": rg}))


def _drive(backend: GraphBackend, items, alias: set[int], shift: float = 1.0, every_node: bool = False):
    """Feed every keyframe; for the keys in ``alias`` the first registration of the keyframe (the
    nearest node's; with ``every_node`` every one) is accepted ``shift`` m off the prediction along
    the node's x (the corridor's aliasing). Returns (nodes, active factors) after each lap."""
    backend.set_scan_source(lambda key: items[key].keyframe.xy)
    loops, register_to = backend.loops, backend.loops.register_to
    state = {"key": -1, "asked": 0}

    def register(b, query, guess):
        out = register_to(b, query, guess)
        state["asked"] += 1
        if state["key"] not in alias or (state["asked"] > 1 and not every_node):
            return out
        cov = out[2] if out[2] is not None else np.diag([0.05, 0.05, 0.02]) ** 2
        return "accepted", guess + np.array([shift, 0.0, 0.0]), cov, *out[3:]

    loops.register_to = register
    per_lap = []
    for item in items:
        state["key"], state["asked"] = item.keyframe.key, 0
        backend.update(item, SimpleNamespace(index=item.keyframe.key, t=item.keyframe.t))
        if item.keyframe.key % LAP == 0 and item.keyframe.key:
            per_lap.append((len(backend.graph.keys), backend.graph.factor_count))
    return per_lap


def _rms_after_budget(backend: GraphBackend, truth: np.ndarray) -> float:
    poses = backend.poses()
    est = np.array([poses[k] for k in range(len(truth))])
    err = np.hypot(*(est[:, :2] - truth[:, :2]).T)[BUDGET:]
    return float(np.sqrt(np.mean(err ** 2)))


@pytest.fixture(scope="module")
def aliased():
    """Laps 3-5 with every fourth keyframe's nearest-node registration a 1 m alias."""
    items, truth = _laps(LAPS, seed=9)
    alias = set(range(BUDGET + 2, LAPS * LAP + 1, 4))
    out = {}
    for name, opinions in (("on", None), ("off", 0)):   # off: the rules before both (no full places either)
        backend = _backend() if opinions is None else _backend(second_opinions=opinions, full_place_nodes=0)
        out[name] = (backend, _drive(backend, items, alias))
    return out, alias, truth


def test_aliases_on_a_repeated_route_add_no_node(aliased):
    """Another pass's node registers the aliased keyframe where the odometry put it: it attaches there
    (``second_opinion``), so laps 3-5 add no node; without second opinions each alias is a node."""
    out, alias, truth = aliased
    backend, per_lap = out["on"]
    red = backend.reduced
    assert red.config.second_opinions > 0                       # the default (configs/slam.yaml)
    assert red.outcomes["adopted"] == BUDGET
    assert red.outcomes["second_opinion"] >= 0.8 * len(alias), red.outcomes
    nodes = [n for n, _ in per_lap]
    assert nodes[-1] - nodes[1] <= 2, (nodes, red.outcomes)      # flat after the budget
    assert _rms_after_budget(backend, truth) < 0.05
    off = out["off"][0].reduced
    assert off.outcomes["refused_correction"] >= 0.8 * len(alias) and "second_opinion" not in off.outcomes
    assert off.nodes - BUDGET >= 0.6 * len(alias), off.outcomes


def test_an_odometry_slip_is_re_anchored_not_a_node():
    """A 0.2 m wheel slip in lap 3 puts the predictions off by more than max_correction: the nearest
    node's registration and another pass's agree on where the keyframe is, so it is re-anchored
    there (``reanchored``: no factor, no node; here 6 keyframes on, the first registrations taking
    part of the slip within max_correction) and the next keyframes attach as before, on the truth;
    without second opinions the slip makes nodes (measured 4)."""
    items, truth = _laps(4, seed=10)
    slip = BUDGET + 20
    item = items[slip]
    items[slip] = dataclasses.replace(item, wheel_delta=item.wheel_delta + np.array([0.2, 0.0, 0.0]))
    counts = {}
    for name, kw in (("on", {}), ("off", {"second_opinions": 0, "full_place_nodes": 0})):
        backend = _backend(**kw)
        _drive(backend, items, set())
        counts[name] = (backend.reduced.nodes, dict(backend.reduced.outcomes))
        if name == "on":
            poses = backend.poses()
            after = np.array([poses[k] for k in range(slip + 10, len(truth))])   # re-anchored within a few (measured 6)
            assert np.hypot(*(after[:, :2] - truth[slip + 10:, :2]).T).max() < 0.08
            assert _rms_after_budget(backend, truth) < 0.05
    assert counts["on"][1].get("reanchored", 0) >= 1 and counts["on"][0] == BUDGET, counts["on"]
    assert counts["off"][0] >= BUDGET + 2 and "reanchored" not in counts["off"][1], counts


def test_agreeing_aliases_a_metre_away_are_not_re_anchored():
    """Every registration of one keyframe 1 m off (aliases that agree with each other): re-anchoring
    would move the keyframe out of the place asked (more than merge_distance), so it is refused as
    before (``refused_correction``) and no keyframe sits 1 m off the truth."""
    items, truth = _laps(3, seed=11)
    key = BUDGET + 15
    backend = _backend()
    _drive(backend, items, {key}, every_node=True)
    red = backend.reduced
    assert "reanchored" not in red.outcomes and red.outcomes["refused_correction"] == 1, red.outcomes
    poses = backend.poses()
    assert np.hypot(*(poses[key][:2] - truth[key, :2])) < 0.2


def test_no_re_anchoring_twice_in_a_row():
    """Two keyframes in a row registered 0.2 m further along by every node (agreeing aliases within
    merge_distance): the first is re-anchored, the second, whose prediction rests on that, is not (the
    rule before decides: a node), so aliases cannot walk the keyframes down a corridor; a later keyframe,
    predicted off from that node, is re-anchored back onto the truth (measured: 2 re-anchored). Full
    places off, so that the rule before is the one that makes nodes."""
    items, truth = _laps(3, seed=11)
    key = BUDGET + 15
    backend = _backend(full_place_nodes=0)
    _drive(backend, items, {key, key + 1}, shift=0.2, every_node=True)
    red = backend.reduced
    assert red.outcomes["refused_correction"] == 1 and red.outcomes["reanchored"] >= 1, red.outcomes
    assert red.node_keyframe[red.place_of(key)[0]] != key and red.node_keyframe[red.place_of(key + 1)[0]] == key + 1
    poses = backend.poses()
    assert np.hypot(*(poses[len(truth) - 1][:2] - truth[-1, :2])) < 0.05


def test_second_opinion_config_check():
    from mmwave_slam.backend.config import ReducedGraphConfig

    with pytest.raises(ValueError):
        ReducedGraphConfig(second_opinions=-1)
    with pytest.raises(ValueError):
        ReducedGraphConfig(full_place_nodes=-1)
    with pytest.raises(ValueError):
        ReducedGraphConfig(full_place_distance=0.0)


def _refusing(backend: GraphBackend, items, refused: set[int]) -> list[int]:
    """Feed every keyframe with every registration of the keys in ``refused`` refused (``ambiguous``:
    the corridor's aliasing); returns the node count after each lap."""
    backend.set_scan_source(lambda key: items[key].keyframe.xy)
    loops, register_to, state = backend.loops, backend.loops.register_to, {"key": -1}

    def register(b, query, guess):
        if state["key"] in refused:
            return "ambiguous", np.asarray(guess, dtype=np.float64), None, 0.0, float("nan")
        return register_to(b, query, guess)

    loops.register_to = register
    nodes = []
    for item in items:
        state["key"] = item.keyframe.key
        backend.update(item, SimpleNamespace(index=item.keyframe.key, t=item.keyframe.t))
        if item.keyframe.key % LAP == 0 and item.keyframe.key:
            nodes.append(len(backend.graph.keys))
    return nodes


def test_a_place_with_two_nodes_takes_no_more():
    """Laps 3-5 with the registrations of a 10-keyframe stretch per lap refused (2 m, more than the
    1 m chain_distance): the rule before ends the chain there with a node each lap. Laps 1-2 left two
    nodes in every place (``full_place_nodes`` 2 within 0.1 m), so those keyframes stay on the odometry
    chain instead (``place_full``): no node after the budget, the poses on the truth; with
    ``full_place_nodes`` 0 the nodes come back."""
    items, truth = _laps(LAPS, seed=9)
    refused = {lap * LAP + 20 + k for lap in range(2, LAPS) for k in range(10)}
    full = _backend()
    nodes = _refusing(full, items, refused)
    red = full.reduced
    assert red.config.full_place_nodes == 2                      # the default (configs/slam.yaml)
    assert red.outcomes["place_full"] >= 10 and red.nodes == BUDGET, red.outcomes
    assert nodes[-1] == nodes[1] and _rms_after_budget(full, truth) < 0.05
    off = _backend(full_place_nodes=0)
    _refusing(off, items, refused)
    assert off.reduced.nodes - BUDGET >= 3 and "place_full" not in off.reduced.outcomes, off.reduced.outcomes
