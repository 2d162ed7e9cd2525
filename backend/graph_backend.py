"""The graph side of the pipeline: keyframe selection over the frontend's candidates, wheel + ICP
factors composed since the last keyframe, iSAM2 updates with a clean fallback when one fails, and loop
search (:class:`GraphBackend` -> :class:`OnlineBackend` -> :class:`~mmwave_slam.backend.graph.PoseGraph`
+ :class:`~mmwave_slam.backend.loop_closure.LoopCloser`; optional reduced pose graph). Poses are (x m,
y m, yaw rad) in ``map``; :class:`~mmwave_slam.backend.pipeline.SlamPipeline` drives it.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass
from typing import Callable

import numpy as np

from mmwave_slam.backend.allocator import Trimmer
from mmwave_slam.backend.candidates import Candidate, chain_steps, span_scale
from mmwave_slam.backend.config import BackendConfig
from mmwave_slam.backend.graph import GraphUpdateError, PoseGraph, as_array
from mmwave_slam.backend.keyframes import Keyframe, KeyframeSelector
from mmwave_slam.backend.loop_closure import LoopCloser, LoopRecord
from mmwave_slam.backend.reduced_graph import ReducedGraph
from mmwave_slam.backend.wheel_recalibration import WheelRecalibration
from mmwave_slam.frontend.icp import IcpStep, compose


MAX_ERRORS_KEPT = 20   # error messages kept verbatim (all are counted)


@dataclass(eq=False)
class KeyframeUpdate:
    """One keyframe entering the graph: key, the candidate it came from, time (s), its pose in
    ``map`` right after the update, the composed ICP step (None for the first), the loop
    candidates of its search, the wall time (ms) of the graph update and the loop search, and the
    number of iSAM2 updates the graph had made when this keyframe's work ended (``graph_updates``:
    exact at any lag, unlike reading ``graph.update_seconds`` from a listener) and its pose count
    (``graph_nodes``: the keyframes so far, fewer with the reduced graph)."""

    key: int
    candidate: int
    t: float
    pose: np.ndarray
    keyframe: Keyframe
    icp: IcpStep | None
    loops: list[LoopRecord]
    graph_ms: float
    loop_ms: float
    graph_updates: int = 0
    graph_nodes: int = 0


@dataclass(eq=False)
class KeyframeInput:
    """A keyframe with the wheel increment + covariance and the ICP step measured since the
    previous keyframe (frame of the previous keyframe; all None for the first)."""

    keyframe: Keyframe
    wheel_delta: np.ndarray | None = None
    wheel_covariance: np.ndarray | None = None
    icp: IcpStep | None = None
    #: (k_t, var k_t) the wheel increment was calibrated with ((1, 0): not yet; None: not known or mixed)
    wheel_scale: tuple[float, float] | None = None


class OnlineBackend:
    """Pose graph + loop closure, fed one :class:`KeyframeInput` at a time."""

    def __init__(self, config: BackendConfig | None = None):
        self.config = cfg = config or BackendConfig()
        self.graph = PoseGraph(cfg.graph)
        self.loops = LoopCloser(self.graph, cfg.loop_closure)
        self.icp_failures = 0
        self.wheel_fallbacks = 0   # keyframes re-added on the wheel factor after a failed update
        self.bridged = 0           # keyframes that entered only on the weak bridge factor
        self.refused: Counter = Counter()   # keyframes whose factors were refused (bad input), by error type
        self.refused_messages: list[str] = []   # their messages (the first MAX_ERRORS_KEPT)
        cal = cfg.kinematics.calibration   # nothing to wait for when no sensor measures the translation scale
        self.recalibration = WheelRecalibration(self.graph, cfg.graph.recalibrate_wheel_factors and cal.enabled
                                                and (cal.doppler_translation or cal.icp_translation))
        self._wheel_factor: tuple | None = None   # (id, i, j, delta, cov) of the wheel factor just queued

    def add(self, item: KeyframeInput, search_loops: bool = True, cloud: np.ndarray | None = None) -> np.ndarray:
        """Add the keyframe's pose and factors, update iSAM2, search loops; returns its pose (map).
        ``cloud``: the local cloud of its scan context (default the loop closer's).

        A keyframe whose factors are refused (ValueError: bad covariance, no wheel increment) leaves
        nothing queued and enters on the bridge factor (counted in :attr:`refused`), so the next
        keyframe still has its predecessor in the graph."""
        kf, graph = item.keyframe, self.graph
        self._wheel_factor = None
        if kf.key == 0:
            graph.add_pose(0, kf.odom)
            graph.update()
        elif self._queued(item, self._queue):
            try:
                graph.update()
                self._committed_wheel(item)
            except GraphUpdateError:   # rolled back (counted in graph.update_failures): retry on the wheel factor alone
                if self._queued(item, self._queue_wheel):
                    try:
                        graph.update()
                        self._committed_wheel(item)
                        self.wheel_fallbacks += 1
                    except GraphUpdateError:   # still rolled back: bridge the key so later keyframes connect
                        self._bridge(kf.key, item.wheel_delta)
        self.recalibration.on_keyframe(item.wheel_scale)
        self.loops.add_keyframe(kf, cloud)
        if search_loops:
            self.loops.search(kf.key)
        return graph.latest

    def _queued(self, item: KeyframeInput, queue: Callable[[KeyframeInput], None]) -> bool:
        """Run ``queue(item)``; on ValueError discard what it queued, count it, bridge the key and
        return False."""
        try:
            queue(item)
            return True
        except ValueError as exc:
            self.graph.discard_pending()
            self.refused[type(exc).__name__] += 1
            if len(self.refused_messages) < MAX_ERRORS_KEPT:
                self.refused_messages.append(f"keyframe {item.keyframe.key}: {exc}")
            self._bridge(item.keyframe.key, np.zeros(3) if item.wheel_delta is None else item.wheel_delta)
            return False

    def _committed_wheel(self, item: KeyframeInput) -> None:
        """The keyframe's update went in: its wheel factor may wait for the wheel scale (``recalibration``)."""
        if self._wheel_factor is not None:
            self.recalibration.added(*self._wheel_factor, item.wheel_scale)

    def _add_wheel(self, item: KeyframeInput) -> None:
        key = item.keyframe.key
        fid = self.graph.add_between(key - 1, key, item.wheel_delta, item.wheel_covariance, "wheel")
        self._wheel_factor = (fid, key - 1, key, item.wheel_delta, item.wheel_covariance)

    def _queue_wheel(self, item: KeyframeInput) -> None:
        """Queue a keyframe's pose on its wheel factor alone (the retry after a failed update)."""
        self.graph.add_pose(item.keyframe.key, compose(self.graph.latest, item.wheel_delta))
        self._add_wheel(item)

    def _queue(self, item: KeyframeInput) -> None:
        """Queue a keyframe's pose and its wheel / ICP factors (ValueError on bad input)."""
        kf, graph = item.keyframe, self.graph
        if item.wheel_delta is None:
            raise ValueError(f"keyframe {kf.key} has no wheel increment")
        icp_ok = item.icp is not None and item.icp.ok
        step = item.icp.fused if icp_ok else item.wheel_delta
        graph.add_pose(kf.key, compose(graph.latest, step))
        if not icp_ok or graph.config.wheels_with_icp:
            self._add_wheel(item)
        if icp_ok:
            graph.add_between(kf.key - 1, kf.key, item.icp.delta, item.icp.covariance, "icp")
        else:
            self.icp_failures += int(item.icp is not None)

    def _bridge(self, key: int, wheel_delta: np.ndarray) -> None:
        """Add ``key`` on one weak, well-conditioned between factor (``graph.bridge_sigmas``; a
        non-finite wheel increment counts as no motion) after both of its updates failed or its
        factors were refused."""
        graph = self.graph
        delta = np.nan_to_num(np.asarray(wheel_delta, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        graph.add_pose(key, compose(graph.latest, delta))
        graph.add_between(key - 1, key, delta, np.diag(np.square(graph.config.bridge_sigmas)), "wheel")
        graph.update()
        self.bridged += 1


class GraphBackend:
    """Candidates -> keyframes -> iSAM2 graph + loops (:class:`OnlineBackend`)."""

    def __init__(self, config: BackendConfig):
        self.config = config
        self.selector = KeyframeSelector(config.keyframes)
        self.online = OnlineBackend(config)
        #: the reduced pose graph when ``backend.reduced_graph.enabled`` (graph keys are then node ids);
        #: with ``full_graph_nodes`` N > 0 it takes over the full graph once that holds N nodes
        rg = config.reduced_graph
        self.reduced = ReducedGraph(self.online, rg) if rg.enabled and rg.full_graph_nodes == 0 else None
        self._keyframe_xy: Callable[[int], np.ndarray] | None = None
        self.switch_refused = ""   # why the full graph could not be handed over (kept full), if so
        self._since: list[Candidate] = []
        #: malloc_trim(0) every backend.memory.trim_every_keyframes keyframes (glibc; outside graph/loop ms)
        self.trimmer = Trimmer(config.memory.trim_every_keyframes)

    @property
    def graph(self):
        return self.online.graph

    @property
    def loops(self):
        return self.online.loops

    def select(self, cand: Candidate) -> KeyframeInput | None:
        """Offer one candidate to the keyframe selector; when admitted, the keyframe with the wheel
        and ICP steps composed over the candidates since the previous keyframe, else None."""
        kf = self.selector.offer(cand.t, cand.odom, cand.scan)
        if kf is None:
            self._since.append(cand)
            return None
        span = [*self._since, cand]
        item = KeyframeInput(kf) if kf.key == 0 else KeyframeInput(kf, *chain_steps(span), span_scale(span))
        self._since = [cand]
        return item

    def add(self, cand: Candidate) -> KeyframeUpdate | None:
        """Offer one candidate; returns the update when it became a keyframe. ValueError on a
        candidate the graph refuses (non-finite pose, bad covariance)."""
        item = self.select(cand)
        return None if item is None else self.update(item, cand)

    def update(self, item: KeyframeInput, cand: Candidate) -> KeyframeUpdate:
        """Add a selected keyframe (from ``cand``) to the graph, update iSAM2 and search loops.
        Touches only the graph and the loop closer (safe on a worker thread, one at a time)."""
        return self.search(item, cand, self.add(item))

    def add(self, item: KeyframeInput) -> tuple[int | None, float]:
        """The first half of :meth:`update`: the keyframe's factors and iSAM2 update. Returns what
        :meth:`search` needs (the reduced graph's node, the ms it took); nothing else may touch the
        graph in between."""
        start = time.perf_counter()
        self._switch_when_full()
        if self.reduced is None:
            self.online.add(item, search_loops=False)
            node = None
        else:
            node = self.reduced.add(item)
        return node, (time.perf_counter() - start) * 1e3

    def search(self, item: KeyframeInput, cand: Candidate, added: tuple[int | None, float]) -> KeyframeUpdate:
        """The second half of :meth:`update`: the loop search of the keyframe :meth:`add` just added."""
        kf, (node, graph_ms) = item.keyframe, added
        start = time.perf_counter()
        loops = self.online.loops.search(kf.key) if self.reduced is None else self.reduced.search(node)
        loop_ms = (time.perf_counter() - start) * 1e3
        self.trimmer.tick()
        return KeyframeUpdate(kf.key, cand.index, cand.t, self.latest(), kf, item.icp, loops,
                              graph_ms, loop_ms, len(self.graph.update_seconds), len(self.graph.keys))

    def _switch_when_full(self) -> None:
        """Hand the full graph to a reduced graph once it holds ``reduced_graph.full_graph_nodes`` nodes."""
        rg = self.config.reduced_graph
        if (self.reduced is not None or not rg.enabled or self.switch_refused
                or len(self.graph.keys) < rg.full_graph_nodes):
            return
        try:
            self.reduced = ReducedGraph.adopt(self.online, rg, self.loops.keyframes[:len(self.graph.keys)])
        except ValueError as exc:   # a keyframe lost its graph update: stay on the full graph
            self.switch_refused = str(exc)
            return
        self.online.recalibration.stop("the reduced graph took over before the wheel scale settled")
        if self._keyframe_xy is not None:
            self.set_scan_source(self._keyframe_xy)

    def poses(self, values=None) -> dict[int, np.ndarray]:
        """Every keyframe's pose (key -> (x, y, yaw)): the current iSAM2 estimate, or from the graph
        poses in ``values`` (gtsam.Values of the graph's keys, e.g. a batch result)."""
        if self.reduced is not None:
            return self.reduced.poses(values)
        poses = dict(zip(self.graph.keys, self.graph.poses()))
        return poses if values is None else {k: as_array(values.atPose2(k)) for k in poses}

    def keyframe_poses(self, keys: list[int]) -> np.ndarray:
        """(K, 3) current iSAM2 poses (map) of keyframes ``keys`` (updated ones), read one by one (no full estimate)."""
        if self.reduced is None:
            return np.array([self.graph.pose(k) for k in keys]).reshape(-1, 3)
        places = [self.reduced.place_of(k) for k in keys]
        return np.array([compose(self.graph.pose(n), off) for n, off in places]).reshape(-1, 3)

    def latest(self) -> np.ndarray:
        """The newest keyframe's pose (map) after the last update."""
        return self.graph.latest if self.reduced is None else self.reduced.latest()

    def graph_poses(self, poses: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
        """Keyframe poses (key -> pose) -> poses of the graph's keys (the same without the reduced graph)."""
        return poses if self.reduced is None else self.reduced.node_poses(poses)

    def set_scan_source(self, keyframe_xy: Callable[[int], np.ndarray]) -> None:
        """Where the loop closer (and the reduced graph) read a keyframe's planar points (key -> (N, 2))
        once its ``xy`` was released."""
        self._keyframe_xy = keyframe_xy
        if self.reduced is None:
            self.loops.stored_xy = keyframe_xy
        else:
            self.reduced.keyframe_xy = keyframe_xy
            self.loops.stored_xy = self.reduced.node_xy

    def loop_counts(self) -> dict[str, int]:
        """Loop candidates per outcome ("accepted" or the reason of rejection)."""
        return self.loops.counts()
