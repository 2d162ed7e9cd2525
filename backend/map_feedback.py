"""The backend's keyframe poses fed back to the ICP's local map (``frontend.icp.replace_map``, off by default).

Right after keyframe n's update, the thread that ran it (the frame path inline, the keyframe worker
otherwise) reads the backend's poses of the keyframes whose scans the ICP's local map still holds
(:meth:`MapFeedback.estimate`); the frame path keeps them (:meth:`MapFeedback.keep`) and, when keyframe
n + D is added, re-places the local map at them (:meth:`MapFeedback.feed`,
``IcpOdometry.replace_map``). D = max(``replace_delay``, the pipeline's lag) puts every re-placement at
the same point of the candidate stream inline and on the worker, so both give the same bytes. Why and
what it measured: docs/frontend.md "Why the ICP over-rotates turns". Poses (x m, y m, yaw rad) in ``map``.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class MapFeedback:
    """One pipeline's feedback state; ``frontend`` has ``icp`` (an ``IcpOdometry``), ``backend`` has
    ``keyframe_poses(keys) -> (K, 3)``."""

    def __init__(self, frontend, backend, delay: int):
        if delay < 0:
            raise ValueError(f"delay must be >= 0 keyframes, got {delay}")
        self.frontend, self.backend, self.delay = frontend, backend, int(delay)
        self._recent: deque[tuple[int, float]] = deque()                 # (key, t) the local map may hold
        self._estimates: dict[int, tuple[list[float], np.ndarray]] = {}  # key -> (times, poses) right after it

    @classmethod
    def of(cls, config, frontend, backend, lag: int) -> MapFeedback | None:
        """The feedback a SLAM config asks for (``frontend.icp.replace_map``), or None."""
        icp = config.frontend.icp
        return cls(frontend, backend, max(icp.replace_delay, lag)) if icp.replace_map else None

    def near(self, key: int, t: float) -> list[tuple[int, float]]:
        """Frame path, keyframe ``key`` (time ``t`` s) added: (key, t) of the keyframes (this one
        included) whose scans the ICP's local map still holds."""
        recent, times = self._recent, self.frontend.icp.local_map.times
        recent.append((key, t))
        while recent and (not times or recent[0][1] < times[0]):
            recent.popleft()
        return list(recent)

    def estimate(self, near: list[tuple[int, float]] | None) -> tuple[list[float], np.ndarray] | None:
        """(times, poses (K, 3)) of the keyframes ``near`` in the backend's current estimate, or None
        when it cannot be read (e.g. a key lost with a failed update: no feedback this time). Run right
        after a keyframe's update by the thread that ran it."""
        if not near:
            return None
        try:
            return [t for _, t in near], self.backend.keyframe_poses([k for k, _ in near])
        except Exception:  # noqa: BLE001
            return None

    def keep(self, key: int, est: tuple[list[float], np.ndarray] | None) -> None:
        """Frame path: hold the estimate made right after keyframe ``key``'s update until its use."""
        if est is not None:
            self._estimates[key] = est

    def feed(self, key: int) -> bool:
        """Frame path, keyframe ``key`` added: re-place the local map at the estimate made right after
        keyframe ``key - delay`` (older ones are dropped); whether the map was rebuilt. Errors of
        ``replace_map`` propagate (the caller keeps the map as it is)."""
        due = key - self.delay
        est = self._estimates.pop(due, None)
        for old in [k for k in self._estimates if k < due]:
            del self._estimates[old]
        return est is not None and bool(self.frontend.icp.replace_map(*est))
