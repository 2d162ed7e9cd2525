"""The online SLAM pipeline: frontend chain + iSAM2 pose graph with loop closure, one event at a time.

The same code serves live runs and log replays. :class:`SlamPipeline` feeds each event to the
:class:`~mmwave_slam.backend.frontend_chain.FrontendChain` (odometry, merge, Doppler, upsampler,
accumulation, ICP odometry -> keyframe candidates) and each candidate to :class:`GraphBackend`
(keyframe selection, wheel + ICP factors composed over the candidates since the last keyframe,
iSAM2 update, loop search). On a threaded pipeline (``pipeline.keyframe_worker``: "thread", or "auto"
and ``live``) with ``pipeline.keyframe_lag`` = L > 0 the graph update + loop search
of each keyframe run in order on one worker thread, and a keyframe is joined at a fixed point of
the event stream - when the L-th keyframe after it is added, or at ``finish``/``pose``/``keyframes``
- so the results do not depend on the thread timing (the worker alone touches the graph while it
runs, in keyframe order; the frontend never reads the graph). A keyframe's update is then delivered
(returned by ``process``, given to listeners) at that join instead of on its own frame. Inline (lag 0)
the iSAM2 update and the loop search run on the next two merged frames, before either can close a
candidate (``FrontendChain.on_frame``): the same order of work and bytes, spread over three frames. Listeners
(``on_keyframe``, ``on_poses_changed``) let the map follow the graph without this stage importing
``mapping``. With ``frontend.icp.replace_map`` the ICP's local map is re-placed at the backend's
keyframe poses (``backend/map_feedback.py``). Poses are (x m, y m, yaw rad) in ``map``
(the first keyframe's odometry pose fixes the gauge); times in s; latencies in ms.
"""

from __future__ import annotations

import time
from array import array
from collections import Counter, deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np
from pydantic import Field

from mmwave_slam.backend.candidates import Candidate, FrameTable, PoseOdometryConfig
from mmwave_slam.backend.config import BackendConfig
from mmwave_slam.backend.frontend_chain import FRONTEND_STAGES, FrontendChain
from mmwave_slam.backend.graph_backend import MAX_ERRORS_KEPT, GraphBackend, KeyframeInput, KeyframeUpdate
from mmwave_slam.backend.keyframe_store import ScanStore
from mmwave_slam.backend.map_feedback import MapFeedback
from mmwave_slam.backend.keyframes import Keyframe, planar_xy
from mmwave_slam.backend.record_log import CandidateLog, UpdateLog
from mmwave_slam.backend.kinematics import relative_pose
from mmwave_slam.configs.robot import Robot, Strict
from mmwave_slam.frontend.config import FrontendConfig
from mmwave_slam.frontend.icp import compose
from mmwave_slam.io.events import Event

STAGES = (*FRONTEND_STAGES, "graph", "loop")


class PipelineConfig(Strict):
    """The ``pipeline:`` section of slam.yaml: glue between the stages."""

    pose_odometry: PoseOdometryConfig = PoseOdometryConfig()
    redraw_every: int = Field(10, ge=1, description="keyframes between two on_poses_changed without a loop")
    batch_at_end: bool = Field(True, description="batch LM over the final graph when the data ends")
    seed: int = Field(0, description="seed of the run's numpy Generator (Doppler RANSAC, upsampler noise)")
    keyframe_lag: int = Field(3, ge=0, description="keyframes whose graph update + loop search may still "
                              "run on the worker thread when a new one is added (0: on the frame path)")
    keyframe_worker: Literal["auto", "thread", "inline"] = Field(
        "auto", description="where a keyframe's graph update + loop search run: thread = the worker "
        "(keyframe_lag > 0), inline = on the frame path (the two merged frames after the candidate's), auto = thread "
        "for a live (real-time) pipeline, inline for a replay as fast as possible (two busy threads under one GIL cost more CPU)")
    # 64 decoded scans: a loop submap needs 2 x submap_keyframes + 1 = 13; measured: no CPU change (docs/performance.md)
    scan_cache: int = Field(64, ge=1, description="candidate scans kept decoded in RAM; the others are on disk")
    # 64 > keyframe_lag + the candidates between two keyframes; measured: docs/performance.md "Bounding the pipeline's records"
    records_in_memory: int = Field(64, ge=1, description="newest candidates / keyframe updates kept as objects; "
                                   "older ones as compact rows (backend/record_log.py)")


@dataclass
class PipelineSettings:
    """What the pipeline reads of a SLAM config (a loaded slam.yaml has these attributes too)."""

    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)




class SlamPipeline:
    """The online SLAM pipeline (see the module docstring). ``process`` never raises on bad input."""

    def __init__(self, robot: Robot, config: PipelineSettings | None = None,
                 rng: np.random.Generator | None = None, live: bool = False):
        self.robot = robot
        self.config = config = config or PipelineSettings()
        worker = config.pipeline.keyframe_worker
        #: keyframes allowed on the worker thread (0: inline); ``live``: events arrive in real time
        self.lag = config.pipeline.keyframe_lag if worker == "thread" or (worker == "auto" and live) else 0
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.frontend = FrontendChain(robot, config.frontend, config.backend.kinematics,
                                      config.pipeline.pose_odometry, self.rng)
        self.backend = GraphBackend(config.backend)
        self.on_keyframe: list[Callable[[KeyframeUpdate], None]] = []
        self.on_poses_changed: list[Callable[[dict[int, np.ndarray]], None]] = []
        keep = config.pipeline.records_in_memory
        self.frontend.candidates = CandidateLog(keep)     # old candidates as compact rows
        self.updates: UpdateLog = UpdateLog(self._candidate_icp, keep)   # KeyframeUpdates, old ones as rows
        self.errors: list[str] = []
        self.error_counts: Counter = Counter()
        self.events = 0
        self._last_t = -np.inf
        self._since_redraw = 0
        self.final_poses: dict[int, np.ndarray] | None = None
        self._worker: ThreadPoolExecutor | None = None
        self._pending: deque[tuple[Future, Candidate]] = deque()   # on the worker, oldest first
        self._deferred: deque[list] = deque()    # inline: [item, cand, near(, added)] for the next frames
        self._ready: list[KeyframeUpdate] = []   # inline updates run on a frame, returned by its process()
        self._worker_since_redraw = 0   # the worker's copy of _since_redraw (it alone touches it)
        self.store = ScanStore(cache=config.pipeline.scan_cache)
        self._keyframe_candidate = array("q")     # keyframe key (0, 1, ...) -> candidate index (-1: none)
        self.backend.set_scan_source(lambda key: planar_xy(self.keyframe_scan(key)))
        #: the backend's poses fed back to the ICP's local map (None: ``frontend.icp.replace_map`` off)
        self.map_feedback = MapFeedback.of(config, self.frontend, self.backend, self.lag)
        if self.lag == 0:
            self.frontend.on_frame = lambda row: self._ready.extend(self._run_deferred(row, step=True))

    # --- feeding -----------------------------------------------------------------------------

    def process(self, event: Event) -> list[KeyframeUpdate]:
        """Consume one time-ordered event; returns the keyframe updates it completed (with the worker:
        the previous keyframe's, joined here). Events out of time order or failing inside a stage
        are counted (``dropped()``, ``errors``) and skipped."""
        self.events += 1
        t = getattr(event, "t", np.nan)
        if not np.isfinite(t):
            self.frontend.drops["event_non_finite_time"] += 1
            return []
        if t < self._last_t:
            self.frontend.drops["event_out_of_order"] += 1
            return []
        self._last_t = t
        try:
            cands = self.frontend.process(event)
        except Exception as exc:  # noqa: BLE001 - bad input is counted, never raised out of process
            self._error("frontend", type(event).__name__, exc)
            cands = []
        ready, self._ready = self._ready, []     # inline keyframe work run on this event's frames
        return ready + self._candidates(cands)

    def finish(self) -> dict[int, np.ndarray]:
        """End of data: flush the frontend, add the last candidates, optionally batch-optimize;
        notifies ``on_poses_changed`` with the final poses and returns them (key -> pose)."""
        try:
            cands = self.frontend.finish()
        except Exception as exc:  # noqa: BLE001
            self._error("frontend", "finish", exc)
            cands = []
        self._candidates(cands)
        self._join()
        self._ready = []        # delivered to the listeners; nothing returns them after the end
        if self._worker is not None:
            self._worker.shutdown()
            self._worker = None
        poses = self.backend.poses() if self.backend.graph.keys else {}
        if poses and self.config.pipeline.batch_at_end and len(poses) > 1:
            try:
                result = self.backend.graph.batch_optimize(self.config.backend.optimize)
                poses = self.backend.poses(result.values)
            except Exception as exc:  # noqa: BLE001 - keep the iSAM2 estimate
                self._error("graph", "batch", exc)
        self.final_poses = poses
        self._notify_poses(poses)
        return poses

    def close(self) -> None:
        """Delete the scan store's file (the pipeline's scans cannot be read after this)."""
        self.store.close()

    def candidate_scan(self, index: int):
        """The scan (MergedScan, base_link) of candidate ``index``: in memory, else from the store."""
        cand = self.frontend.candidates.recent(index)
        scan = cand.scan if cand is not None and cand.index == index else None
        return scan if scan is not None else self.store.get(index)

    def _candidate_icp(self, index: int):
        """The ICP step candidate ``index`` carries (None for an unknown index)."""
        cands = self.frontend.candidates
        return cands[index].icp if 0 <= index < len(cands) else None

    def keyframe_scan(self, key: int):
        """The scan (MergedScan, base_link) of keyframe ``key`` (KeyError for an unknown key)."""
        index = self._candidate_of(key)
        if index is None:
            raise KeyError(key)
        return self.candidate_scan(index)

    def _candidate_of(self, key: int) -> int | None:
        """The candidate index keyframe ``key`` came from, or None for an unknown key."""
        m = self._keyframe_candidate
        index = m[key] if 0 <= key < len(m) else -1
        return index if index >= 0 else None

    def replay(self, candidates: list[Candidate], frames: list) -> list[KeyframeUpdate]:
        """Feed candidates computed by an earlier run (``reoptimize``) instead of events; ``frames``
        (FrameRecord list) replace the frame records (frontend latencies kept, graph/loop re-measured)."""
        self.frontend.frames = FrameTable.of(frames, FRONTEND_STAGES)
        self.frontend.candidates = CandidateLog.of(candidates, self.config.pipeline.records_in_memory)
        return self._candidates(list(candidates), defer=False) + self._join()

    # --- reading -----------------------------------------------------------------------------

    @property
    def pose(self) -> np.ndarray | None:
        """Best current pose of base_link in ``map`` (x, y, yaw) at the latest odometry time: the
        newest keyframe's graph pose moved by the (calibrated) odometry since it. None before the
        first keyframe."""
        self._join()
        if not self.updates:
            return None
        last = self.updates[-1]
        odo = self.frontend.odometry
        try:
            rel = relative_pose(last.keyframe.odom, odo.pose(odo.t_end))
        except ValueError:
            rel = np.zeros(3)
        rel = self.frontend.calibration.apply(rel, np.zeros((3, 3)))[0]   # wheel scales once confident
        return compose(self.backend.latest() if self.final_poses is None else self.final_poses[last.key], rel)

    @property
    def keyframes(self) -> list[tuple[int, float, np.ndarray, object]]:
        """(key, time s, optimized pose in map, scan in base_link) of every keyframe."""
        self._join()
        poses = self.final_poses if self.final_poses is not None else self.backend.poses()
        return [(u.key, u.t, poses[u.key], self.keyframe_scan(u.key)) for u in self.updates if u.key in poses]

    def latency(self) -> dict[str, dict[str, float]]:
        """Per-stage wall time per merged frame (ms): p50, p95, p99, max, mean; plus "total"."""
        return self.frontend.frames.latency_summary(STAGES)

    def dropped(self) -> dict[str, int]:
        """Everything not used, by reason (frontend drops and stage errors)."""
        out = Counter(self.frontend.dropped())
        out.update({f"error_{k}": v for k, v in self.error_counts.items()})
        return {k: int(v) for k, v in sorted(out.items()) if v}

    # --- internals ---------------------------------------------------------------------------

    def _candidates(self, cands: list[Candidate], defer: bool = True) -> list[KeyframeUpdate]:
        """Select keyframes among ``cands``; inline, their graph work waits for the next frames
        (:meth:`_run_deferred`) unless ``defer`` is False (a replay of candidates: no frames)."""
        out: list[KeyframeUpdate] = []
        for cand in cands:
            if cand.scan is not None and cand.index not in self.store:
                self.store.put(cand.index, cand.scan)
            if self._deferred:      # inline: the previous keyframe's work, if unfinished, goes first
                out += self._run_deferred(self._frame_of(cand))
            try:
                item = self.backend.select(cand)
            except Exception as exc:  # noqa: BLE001 - a refused candidate is counted, the run goes on
                self._error("backend", f"candidate {cand.index}", exc)
                cand.scan = None
                continue
            if item is None:
                cand.scan = None
                continue
            key, m = item.keyframe.key, self._keyframe_candidate
            if key >= len(m):
                m.extend([-1] * (key + 1 - len(m)))
            m[key] = cand.index
            fb = self.map_feedback
            lag, near = self.lag, (fb.near(key, cand.t) if fb is not None else None)
            if lag == 0:
                self._deferred.append([item, cand, near])
                if not defer:
                    out += self._run_deferred(self._frame_of(cand))
                continue
            start = time.perf_counter()
            out += self._join(keep=lag - 1)     # the fixed point: keyframe n - lag is in the graph
            graph_ms = (time.perf_counter() - start) * 1e3
            self._feed_map(item.keyframe.key, self._frame_of(cand))
            start = time.perf_counter()
            if self._worker is None:
                self._worker = ThreadPoolExecutor(1, thread_name_prefix="slam-keyframe")
            self._pending.append((self._worker.submit(self._work, item, cand, lag > 1, near), cand))
            self._book(self._frame_of(cand), {"graph": graph_ms + (time.perf_counter() - start) * 1e3})
        return out

    def _run_deferred(self, frame: int | None, step: bool = False) -> list[KeyframeUpdate]:
        """Inline: run the deferred keyframes' graph update and loop search, timed on frame row ``frame``
        (``step``: one of the two halves only, the next one on the next frame); deliver the finished
        updates (listeners) and return them."""
        out: list[KeyframeUpdate] = []
        fb = self.map_feedback
        while self._deferred:
            entry = self._deferred[0]
            item, cand, near = entry[:3]
            try:
                if len(entry) == 3:
                    entry.append(self.backend.add(item))
                    self._book(frame, {"graph": entry[3][1]})
                    if step:
                        break
                upd = self.backend.search(item, cand, entry[3])
            except Exception as exc:  # noqa: BLE001
                self._deferred.popleft()
                self._error("backend", f"candidate {cand.index}", exc)
                continue
            self._deferred.popleft()
            self._book(frame, {"loop": upd.loop_ms})
            if fb is not None:
                start = time.perf_counter()
                fb.keep(upd.key, fb.estimate(near))
                self._book(frame, {"graph": (time.perf_counter() - start) * 1e3})
            out += self._apply(upd)
            self._feed_map(item.keyframe.key, frame)
            if step:
                break
        return out

    def _feed_map(self, key: int, frame: int | None) -> None:
        """Keyframe ``key`` was added: the feedback's re-placement of the ICP's local map, if any (timed
        as ICP on frame row ``frame``; an error keeps the map as it is)."""
        if self.map_feedback is None:
            return
        start = time.perf_counter()
        try:
            self.frontend.counts["icp_map_rebuilds"] += int(self.map_feedback.feed(key))
        except Exception as exc:  # noqa: BLE001
            self._error("frontend", "local map", exc)
        self._book(frame, {"icp": (time.perf_counter() - start) * 1e3})

    def _join(self, keep: int = 0) -> list[KeyframeUpdate]:
        """Wait for the oldest keyframes on the worker until ``keep`` remain; deliver their updates
        (inline: run the deferred ones, timed on the newest frame)."""
        out: list[KeyframeUpdate] = []
        if self._deferred:
            n = len(self.frontend.frames)
            out += self._run_deferred(n - 1 if n else None)
        while len(self._pending) > keep:
            future, cand = self._pending.popleft()
            try:
                upd, poses, est = future.result()
            except Exception as exc:  # noqa: BLE001 - same accounting as the synchronous path
                self._error("backend", f"candidate {cand.index}", exc)
                continue
            if self.map_feedback is not None:
                self.map_feedback.keep(upd.key, est)
            out += self._apply(upd, poses)
        return out

    def _work(self, item: KeyframeInput, cand: Candidate, snapshot: bool, near=None):
        """Worker thread: the keyframe's update and, when later keyframes may already be running at
        its join (lag > 1) and its delivery will notify ``on_poses_changed`` (:meth:`_redraw_due`,
        counted here in the same keyframe order as on delivery), the poses right after it (what the
        synchronous run would notify). None otherwise: a snapshot costs a full iSAM2 estimate."""
        upd = self.backend.update(item, cand)
        est = self.map_feedback.estimate(near) if self.map_feedback is not None else None
        due = self._redraw_due(upd, self._worker_since_redraw + 1)
        self._worker_since_redraw = 0 if due else self._worker_since_redraw + 1
        return upd, (self.backend.poses() if snapshot and due else None), est

    def _redraw_due(self, upd: KeyframeUpdate, since: int) -> bool:
        """Whether delivering ``upd`` notifies the pose listeners (a loop accepted, or ``since``
        keyframes delivered since the last notification reached ``redraw_every``)."""
        return any(r.accepted for r in upd.loops) or since >= self.config.pipeline.redraw_every

    def _frame_of(self, cand: Candidate) -> int | None:
        """Row (in ``frontend.frames``) of the last frame of ``cand``, or None."""
        return self.frontend.frames.last_of(cand.index)

    def _book(self, frame: int | None, ms: dict[str, float]) -> None:
        """Add wall time (ms) spent on the frame path to the per-stage latency of frame row ``frame``."""
        if frame is not None:
            for stage, v in ms.items():
                self.frontend.frames.add_ms(frame, stage, v)

    def _apply(self, upd: KeyframeUpdate, poses: dict[int, np.ndarray] | None = None) -> list[KeyframeUpdate]:
        """Record a finished keyframe update and notify the listeners (``poses``: the graph's poses
        right after it, read from the graph when None). Listeners must not read the graph itself:
        with lag > 1 the worker may be updating it."""
        self.updates.append(upd)
        for listener in self.on_keyframe:
            try:
                listener(upd)
            except Exception as exc:  # noqa: BLE001 - a failing listener must not stop SLAM
                self._error("listener", f"keyframe {upd.key}", exc)
        self._release(upd.key, upd.keyframe)
        self._since_redraw += 1
        if self._redraw_due(upd, self._since_redraw):
            self._notify_poses(self.backend.poses() if poses is None else poses)
        return [upd]

    def _release(self, key: int, kf: Keyframe) -> None:
        """Drop the in-memory scan of a delivered keyframe (and its candidate): the store has it."""
        index = self._candidate_of(key)
        if index is None or index not in self.store:
            return
        kf.scan, kf.xy = None, None
        cand = self.frontend.candidates.recent(index)
        if cand is not None and cand.index == index:
            cand.scan = None

    def _notify_poses(self, poses: dict[int, np.ndarray]) -> None:
        self._since_redraw = 0
        for listener in self.on_poses_changed:
            try:
                listener(poses)
            except Exception as exc:  # noqa: BLE001
                self._error("listener", "poses", exc)

    def _error(self, stage: str, what: str, exc: Exception) -> None:
        self.error_counts[f"{stage}_{type(exc).__name__}"] += 1
        if len(self.errors) < MAX_ERRORS_KEPT:
            self.errors.append(f"{stage} ({what}): {type(exc).__name__}: {exc}")
