"""Reduced pose graph (Johannsson, Kaess, Fallon, Leonard, ICRA 2013, "Temporally scalable visual
SLAM using a reduced pose graph"): the graph grows with the explored area, not with time.

Every keyframe either becomes a graph *node* (new ground) or is *attached* to an existing node n
with an offset d (its pose in n's frame, from a verified registration of its local cloud on n's
submap); its pose in ``map`` is pose(n) (+) d with the node's current estimate. The odometry since
the last node the robot was at becomes one node-to-node factor (kind "odometry"), information-weighted
fused with the one already between that pair (the old one leaves iSAM2 through ``removeFactorIndices``).

Keyframe k, with the odometry step s from keyframe k-1 (at node a with offset d): D = d (+) s,
predicted = pose(a) (+) D. The nearest node b within ``merge_distance`` / ``merge_angle`` (a node made
within ``recent_travel`` m only within ``recent_merge_distance`` / ``recent_merge_angle``) takes k when
k's local cloud registers on b's submap (:meth:`LoopCloser.register_to`) within ``max_correction`` /
``max_correction_angle`` of the prediction and the factor a -> b agrees with the one there
(``fuse_chi2``). A larger correction is asked of up to ``second_opinions`` other near nodes: one that
confirms the prediction takes k (``second_opinion``), one that agrees with b's registration re-anchors
k at b without a factor (``reanchored``); else it is ``refused_correction`` (a loop still to close).
A refused k in mapped ground stays on the odometry chain (at a with offset D) for ``chain_distance`` m /
``chain_angle`` rad since the last verified placement (not a refused correction), and any k where
``full_place_nodes`` nodes lie within ``full_place_distance`` / ``merge_angle`` of the prediction stays
on it too (``place_full``: a route that only repeats stops adding nodes). Otherwise k becomes node n,
on OnlineBackend's wheel + ICP factors when k-1 is node n-1, else on one factor a -> n = D; loops are
searched for new nodes only. The rules and their measurements: docs/backend.md "Reduced pose graph".
Poses (x m, y m, yaw rad) in ``map``; increments in the frame of their first pose with 3 x 3
covariances in that frame (the convention of ``PoseGraph.add_between``).
"""

from __future__ import annotations

import dataclasses
from array import array
from collections import Counter, deque
from typing import TYPE_CHECKING, Callable

import gtsam
import numpy as np

from mmwave_slam.backend.candidates import compose_with_covariance
from mmwave_slam.backend.config import ReducedGraphConfig
from mmwave_slam.backend.graph import GraphUpdateError
from mmwave_slam.backend.keyframes import Keyframe
from mmwave_slam.backend.kinematics import relative_pose, wrap_angle
from mmwave_slam.backend.loop_closure import LoopRecord
from mmwave_slam.backend.loop_verify import join_clouds
from mmwave_slam.backend.pair_factors import PairFactors, compose_many, fuse, invert
from mmwave_slam.backend.spill_rows import SpillRows
from mmwave_slam.frontend.icp import compose

if TYPE_CHECKING:
    from mmwave_slam.backend.graph_backend import KeyframeInput, OnlineBackend


PLACE_CHUNK = 1024   # keyframe places per scratch-file chunk: 32..64 KiB in RAM


class ReducedGraph:
    """Keyframes -> nodes or attachments of an :class:`OnlineBackend`'s graph (see the module doc).

    Graph keys and loop-closer keys are node ids 0, 1, ...; keyframe keys are the selector's.
    ``keyframe_xy(key)`` gives a keyframe's planar points once its ``xy`` was released (the
    pipeline's scan store); per keyframe only a node id and an offset (32 bytes) are kept, the newest
    ``PLACE_CHUNK``..2x in RAM and older ones in a scratch file (:class:`SpillRows`)."""

    def __init__(self, online: "OnlineBackend", config: ReducedGraphConfig):
        self.online, self.config = online, config
        self.graph, self.loops = online.graph, online.loops
        self.node_keyframe = array("q")      # node id -> keyframe key
        self._node_travelled = array("d")    # node id -> its keyframe's wheel path length (m)
        self._places = SpillRows(4, PLACE_CHUNK, "mmwave-places-")   # row = key: node id, offset (x, y, yaw) in its frame
        self._offset_cov = np.zeros((3, 3))  # covariance of the newest keyframe's offset
        self._chain_start = (0.0, 0.0)       # (travelled m, offset yaw rad) of the last verified placement
        self._pairs = PairFactors()          # (i<j) -> factor id, z, cov of the pair's odometry factor
        self._window: deque[Keyframe] = deque(maxlen=self.loops.config.submap_keyframes + 1)
        self._query = np.zeros((0, 2))
        self.keyframe_xy: Callable[[int], np.ndarray] | None = None
        self._reanchored = (False, False)    # (the previous keyframe, this one) re-anchored
        self.outcomes: Counter = Counter()   # per keyframe: node / attached / refused_<why>; edges: fused / edges

    @classmethod
    def adopt(cls, online: "OnlineBackend", config: ReducedGraphConfig, keyframes: list[Keyframe]) -> "ReducedGraph":
        """A reduced graph taking over a full graph built so far: ``keyframes`` (keys 0..n-1, each
        the graph pose of the same key) become nodes 0..n-1 with zero offsets (outcome ``adopted``)."""
        n = len(keyframes)
        if [k.key for k in keyframes] != list(range(n)) or list(online.graph.keys) != list(range(n)):
            raise ValueError(f"adopt needs keyframes and graph keys 0..{n - 1} (graph has {len(online.graph.keys)})")
        out = cls(online, config)
        for kf in keyframes:
            out.node_keyframe.append(kf.key)
            out._node_travelled.append(kf.travelled)
        out._places.extend(np.column_stack([np.arange(n, dtype=np.float64), np.zeros((n, 3))]))
        out._window.extend(keyframes[-out._window.maxlen:])
        if keyframes:
            out._chain_start = (keyframes[-1].travelled, 0.0)
        out.outcomes["adopted"] = n
        return out

    # --- feeding -----------------------------------------------------------------------------

    def add(self, item: "KeyframeInput") -> int | None:
        """Place one keyframe (keys in order 0, 1, ...); returns the new node id, or None when the
        keyframe was attached (by registration, or on the odometry chain). A keyframe without a finite wheel increment becomes a node on the
        bridge factor (``graph.bridge_sigmas``; counted as ``bridged``)."""
        kf = item.keyframe
        if kf.key != len(self._places):
            raise ValueError(f"keyframe {kf.key} out of order: expected key {len(self._places)}")
        self._window.append(kf)
        self._reanchored = (self._reanchored[1], False)
        if kf.key == 0:
            self._query = self._local_cloud(kf.odom)
            return self._chain_node(item)
        a, d = self.place_of(kf.key - 1)
        if item.wheel_delta is None or not np.all(np.isfinite(item.wheel_delta)):   # bad input: bridged node
            self.outcomes["bridged"] += 1
            guess = compose(self.graph.pose(a), d)
            self._query = self._local_cloud(guess)
            return self._edge_node(kf, a, d, np.diag(np.square(self.graph.config.bridge_sigmas)), guess)
        delta, cov = compose_with_covariance(d, self._offset_cov, *self._step(item))
        delta[2] = wrap_angle(delta[2])
        pose_a = self.graph.pose(a)
        predicted = compose(pose_a, delta)
        self._query = self._local_cloud(predicted)
        attached, chainable = self._attach(a, delta, cov, predicted, kf.travelled)
        if attached is not None:
            node, offset, offset_cov = attached
            self._place(node, offset, offset_cov)
            self._chain_start = (kf.travelled, float(offset[2]))
            self.outcomes["attached"] += 1
            return None
        if chainable and self._chain_allows(kf.travelled, delta):
            self._place(a, delta, cov)
            self.outcomes["chained"] += 1
            return None
        if self._place_is_full(predicted):
            self._place(a, delta, cov)
            self.outcomes["place_full"] += 1
            return None
        if a == len(self.node_keyframe) - 1 and self.node_keyframe[a] == kf.key - 1:
            return self._chain_node(item)
        return self._edge_node(kf, a, delta, cov, compose(pose_a, delta))

    def search(self, node: int | None) -> list[LoopRecord]:
        """Loop search for a node just added (nothing for an attached keyframe)."""
        return [] if node is None else self.loops.search(node, query_xy=self._query)

    # --- reading -----------------------------------------------------------------------------

    @property
    def nodes(self) -> int:
        return len(self.node_keyframe)

    def poses(self, values: gtsam.Values | None = None) -> dict[int, np.ndarray]:
        """Every keyframe's pose (key -> (x, y, yaw) in ``map``) from the current estimate or ``values``."""
        n = self.nodes
        if n == 0:
            return {}
        if values is None:
            node_poses = self.graph.poses()
        else:
            node_poses = np.asarray(gtsam.utilities.extractPose2(values), dtype=np.float64).reshape(-1, 3)
        places = self._places.array()
        out = compose_many(node_poses[places[:, 0].astype(np.int64)], places[:, 1:])
        return dict(enumerate(out))

    def latest(self) -> np.ndarray:
        """The newest keyframe's pose (map) from the current estimate."""
        return compose(*self._pose_of(len(self._places) - 1))

    def node_poses(self, poses: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
        """Keyframe poses (key -> pose) -> the graph's node poses (node id -> its keyframe's pose)."""
        return {n: poses[k] for n, k in enumerate(self.node_keyframe) if k in poses}

    def place_of(self, key: int) -> tuple[int, np.ndarray]:
        """(node id, offset (x, y, yaw) in the node's frame) of keyframe ``key`` (an old key reads
        the scratch file; the newest ``PLACE_CHUNK`` are in RAM)."""
        row = self._places.row(key)
        return int(row[0]), row[1:]

    def _pose_of(self, key: int) -> tuple[np.ndarray, np.ndarray]:
        node, offset = self.place_of(key)
        return self.graph.pose(node), offset

    # --- internals ---------------------------------------------------------------------------

    def _step(self, item: "KeyframeInput") -> tuple[np.ndarray, np.ndarray]:
        """Odometry increment k-1 -> k and covariance: ICP fused with the wheels when ICP is ok (ICP
        alone with ``graph.wheels_with_icp`` false), the wheels otherwise."""
        icp = item.icp
        if icp is not None and icp.ok:
            if self.graph.config.wheels_with_icp:
                return icp.fused, icp.fused_covariance
            return icp.delta, icp.covariance
        return item.wheel_delta, item.wheel_covariance

    def _chain_allows(self, travelled: float, delta) -> bool:
        """Whether a keyframe refused by every near node may stay on the odometry chain from the
        previous keyframe's node (offset ``delta``): its path since the last verified placement (a
        node, or an attachment by registration) is at most ``chain_distance`` m and ``chain_angle``
        rad (yaw of the offset against the one placed then)."""
        cfg = self.config
        t0, yaw0 = self._chain_start
        return (cfg.chain_distance > 0 and travelled - t0 <= cfg.chain_distance
                and abs(wrap_angle(float(delta[2]) - yaw0)) <= cfg.chain_angle)

    def _attach(self, a: int, delta, cov, predicted,
                travelled: float) -> tuple[tuple[int, np.ndarray, np.ndarray] | None, bool]:
        """(The node, offset and offset covariance the keyframe attaches to, or None (reason counted);
        whether a refused keyframe may stay on the odometry chain: a node was near the prediction
        (mapped ground) and, for a registration that moves the keyframe more than ``max_correction`` /
        ``max_correction_angle`` that :meth:`_second_opinion` does not settle, the graph is too sure of a and b to be that far off
        (:meth:`_graph_may_be_off`; ``refused_implausible``: the registration or the keyframe's offset
        is off). A correction the graph's uncertainty allows is a loop still to close
        (``refused_correction``): the keyframe becomes a node the loop closer sees (unless its place is full)."""
        cfg = self.config
        poses = self.graph.poses()
        dist = np.hypot(poses[:, 0] - predicted[0], poses[:, 1] - predicted[1])
        turn = np.abs(wrap_angle(poses[:, 2] - predicted[2]))
        recent = np.frombuffer(self._node_travelled, dtype=np.float64) > travelled - cfg.recent_travel
        near = np.where(recent, (dist <= cfg.recent_merge_distance) & (turn <= cfg.recent_merge_angle),
                        (dist <= cfg.merge_distance) & (turn <= cfg.merge_angle))
        if not near.any():
            self.outcomes["no_node_near"] += 1
            return None, False
        order = [int(i) for i in np.flatnonzero(near)[np.argsort(dist[near], kind="stable")]]   # nearest first
        b = order[0]
        guess = relative_pose(poses[b], predicted)
        reason, r, cov_r, _, _ = self.loops.register_to(b, self._query, guess)
        if reason != "accepted":
            self.outcomes[f"refused_{reason}"] += 1
            return None, True
        if self._too_large(r, guess):
            second = self._second_opinion(a, delta, cov, predicted, poses, order, (b, r, cov_r))
            if second is not None:
                return second, True
            if not cfg.refuse_implausible or self._graph_may_be_off(a, b, poses[b], self._correction(r, guess)):
                self.outcomes["refused_correction"] += 1
                return None, False
            self.outcomes["refused_implausible"] += 1
            return None, True
        if not self._edge_agrees(a, b, delta, cov, r, cov_r):
            self.outcomes["refused_inconsistent"] += 1
            return None, True
        return (b, r, cov_r), True

    def _place_is_full(self, predicted) -> bool:
        """Whether ``full_place_nodes`` nodes already lie within ``full_place_distance`` / ``merge_angle``
        of the predicted pose (x, y m, yaw rad): a place mapped that often gets no more nodes, so a
        repeated route stops adding them (the keyframe stays on the odometry chain from its node)."""
        cfg = self.config
        if cfg.full_place_nodes <= 0:
            return False
        poses = self.graph.poses()
        near = ((np.hypot(poses[:, 0] - predicted[0], poses[:, 1] - predicted[1]) <= cfg.full_place_distance)
                & (np.abs(wrap_angle(poses[:, 2] - predicted[2])) <= cfg.merge_angle))
        return int(near.sum()) >= cfg.full_place_nodes

    @staticmethod
    def _correction(r, guess) -> np.ndarray:
        corr = np.asarray(r, dtype=np.float64) - guess
        corr[2] = wrap_angle(corr[2])
        return corr

    def _too_large(self, r, guess) -> bool:
        """Whether registration ``r`` moves the keyframe more than ``max_correction`` /
        ``max_correction_angle`` from ``guess`` (both in the node's frame)."""
        corr = self._correction(r, guess)
        return bool(np.hypot(corr[0], corr[1]) > self.config.max_correction
                    or abs(corr[2]) > self.config.max_correction_angle)

    def _edge_agrees(self, a: int, b: int, delta, cov, r, cov_r) -> bool:
        """For b != a: the factor a -> b = D (+) r^-1 added or fused (:meth:`_edge`); True for b == a."""
        if b == a:
            return True
        z, cz = compose_with_covariance(delta, cov, *invert(r, cov_r))
        z[2] = wrap_angle(z[2])
        return self._edge(a, b, z, cz)

    def _second_opinion(self, a: int, delta, cov, predicted, poses, order: list[int],
                        first: tuple[int, np.ndarray, np.ndarray]) -> tuple[int, np.ndarray, np.ndarray] | None:
        """A too-large correction on node b, asked of up to ``second_opinions`` other near nodes
        (nearest first, none within ``submap_keyframes`` node ids of b or of one asked: another
        pass's submap). One registering k within ``max_correction`` of the prediction takes it as any
        attachment (``second_opinion``; b's registration was an alias). Otherwise, when one registers
        k within ``agree_distance`` / ``agree_angle`` of where b's put it (``first``: b, its registration and covariance), the
        prediction is what is off (k's offset): k is *re-anchored* at b with b's registration and no
        factor (``reanchored``; the graph is not told the off offset), if that moves k at most
        ``merge_distance`` / ``merge_angle`` (it stays in the place whose nodes were asked) and k-1 was
        not re-anchored (aliases that agree, ~1 m or ~0.2 m along a corridor, would otherwise walk
        k down it keyframe by keyframe). None: neither (the caller decides as before)."""
        cfg = self.config
        if cfg.second_opinions == 0:
            return None
        b = first[0]
        at_b = compose(poses[b], first[1])
        span = self.loops.config.submap_keyframes
        asked, agreed = [b], False
        for c in order:
            if len(asked) > cfg.second_opinions:
                break
            if any(abs(c - o) <= span for o in asked):
                continue
            asked.append(c)
            guess = relative_pose(poses[c], predicted)
            reason, r, cov_r, _, _ = self.loops.register_to(c, self._query, guess)
            if reason != "accepted":
                continue
            if not self._too_large(r, guess):
                if self._edge_agrees(a, c, delta, cov, r, cov_r):
                    self.outcomes["second_opinion"] += 1
                    return c, r, cov_r
                continue
            at_c = compose(poses[c], r)
            agreed |= bool(np.hypot(*(at_c[:2] - at_b[:2])) <= cfg.agree_distance
                           and abs(wrap_angle(at_c[2] - at_b[2])) <= cfg.agree_angle)
        moved = at_b - predicted
        if (not agreed or self._reanchored[0] or np.hypot(moved[0], moved[1]) > cfg.merge_distance
                or abs(wrap_angle(moved[2])) > cfg.merge_angle):
            return None
        self.outcomes["reanchored"] += 1
        self._reanchored = (self._reanchored[0], True)
        return first

    def _graph_may_be_off(self, a: int, b: int, pose_b, corr) -> bool:
        """Whether the graph may be off by the correction ``corr`` (x, y, yaw in b's frame) between
        nodes a and b: its chi2 (3 dof, in ``map``) under the sum of their iSAM2 marginal covariances
        (world) is within ``fuse_chi2``. The sum over-states the relative uncertainty of two nodes whose
        estimates are positively correlated (as on a shared chain; first order, the yaw's lever arm
        ignored), so a graph unsure there (a loop not yet closed) allows the correction."""
        c, s = np.cos(pose_b[2]), np.sin(pose_b[2])
        err = np.array([c * corr[0] - s * corr[1], s * corr[0] + c * corr[1], corr[2]])
        cov = self.graph.marginal_covariance(a, world=True) + self.graph.marginal_covariance(b, world=True)
        return float(err @ np.linalg.solve(cov, err)) <= self.config.fuse_chi2

    def _edge(self, a: int, b: int, z, cov) -> bool:
        """Add the factor a -> b, or fuse it into the one already between the pair (replaced in
        iSAM2); False when the two disagree beyond ``fuse_chi2`` or the update failed (rolled back)."""
        i, j = (a, b) if a < b else (b, a)
        if a > b:
            z, cov = invert(z, cov)
        old = self._pairs.get(i, j)
        if old is not None:
            z, cov, chi2 = fuse(old[1], old[2], z, cov)
            if chi2 > self.config.fuse_chi2:
                return False
            self.graph.remove_factor(old[0])
        try:
            fid = self.graph.add_between(i, j, z, cov, "odometry")
            self.graph.update()
        except (GraphUpdateError, ValueError):   # refused or rolled back: the old factor is active again
            self.graph.discard_pending()
            return False
        self._pairs.put(i, j, fid, z, cov)
        self.outcomes["fused" if old is not None else "edges"] += 1
        return True

    def _chain_node(self, item: "KeyframeInput") -> int:
        """New node n after node n-1 = keyframe k-1: OnlineBackend's wheel + ICP factors as today."""
        node = self._node(item.keyframe)
        self.online.add(dataclasses.replace(item, keyframe=node), search_loops=False, cloud=self._query)
        return self._placed_node(item.keyframe, node)

    def _edge_node(self, kf: Keyframe, a: int, delta, cov, guess) -> int:
        """New node n on one odometry factor from node a (the robot was attached to a)."""
        node, graph = self._node(kf), self.graph
        try:
            graph.add_pose(node.key, guess)
            fid = graph.add_between(a, node.key, delta, cov, "odometry")
            graph.update()
            self._pairs.put(a, node.key, fid, delta, cov)
        except (GraphUpdateError, ValueError):   # refused or rolled back: enter on the weak bridge factor
            graph.discard_pending()
            graph.add_pose(node.key, guess)
            graph.add_between(a, node.key, np.nan_to_num(delta), np.diag(np.square(graph.config.bridge_sigmas)), "wheel")
            graph.update()
            self.online.bridged += 1
        self.loops.add_keyframe(node, cloud=self._query)
        return self._placed_node(kf, node)

    def _node(self, kf: Keyframe) -> Keyframe:
        """The loop closer's record of a new node (its points are read through ``keyframe_xy``)."""
        node = Keyframe(self.nodes, kf.t, kf.odom, None, kf.travelled)
        node.xy = None   # type: ignore[assignment]
        return node

    def _placed_node(self, kf: Keyframe, node: Keyframe) -> int:
        self.node_keyframe.append(kf.key)
        self._node_travelled.append(kf.travelled)
        self._place(node.key, np.zeros(3), np.zeros((3, 3)))
        self._chain_start = (kf.travelled, 0.0)
        self.outcomes["node"] += 1
        return node.key

    def _place(self, node: int, offset: np.ndarray, cov: np.ndarray) -> None:
        self._places.append([node, *(float(v) for v in offset)])
        self._offset_cov = np.asarray(cov, dtype=np.float64)

    def xy(self, key: int) -> np.ndarray:
        """Planar points (N, 2) of keyframe ``key``: in memory while in the window, else ``keyframe_xy``."""
        kf = next((k for k in self._window if k.key == key), None)
        if kf is not None and kf.xy is not None:
            return kf.xy
        if self.keyframe_xy is None:
            raise KeyError(f"keyframe {key} has no points in memory and the reduced graph no store")
        return self.keyframe_xy(key)

    def _local_cloud(self, newest: np.ndarray) -> np.ndarray:
        """The newest keyframe (at pose ``newest``, map) and its predecessors (at their current
        estimates: node pose (+) offset) in its frame, voxel-thinned."""
        kfs = list(self._window)
        poses = [newest]
        if len(kfs) > 1:
            nodes = self.graph.poses()
            poses = [compose(nodes[n], o) for n, o in (self.place_of(k.key) for k in kfs[:-1])] + poses
        return join_clouds(newest, np.array(poses), [self.xy(k.key) for k in kfs], self.loops.config.voxel_size)

    def node_xy(self, node: int) -> np.ndarray:
        """Planar points of node ``node`` (the loop closer's ``stored_xy``)."""
        return self.xy(self.node_keyframe[node])
