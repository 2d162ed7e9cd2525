"""The frontend chain the SLAM pipeline drives: events -> merged scans -> keyframe candidates.

A *candidate* is one accumulated scan (:class:`~mmwave_slam.frontend.merge.Accumulator`, in
``base_link`` at its time) with the wheel (or log) odometry increment and the ICP step from the
previous candidate. ICP runs on every candidate, so the backend's keyframe spacing can change later
(``reoptimize``) without re-running the frontend: keyframe edges are compositions of candidate steps.

Odometry comes from :class:`~mmwave_slam.io.events.WheelSpeeds` (robots with encoders) or from
:class:`~mmwave_slam.io.events.OdometryPose` (log replay robots, e.g. CARMEN) through
:class:`PoseOdometry`, which offers the same interface. Increments are (dx m, dy m, dyaw rad) in the
frame of the earlier pose; covariances 3 x 3 in that frame.

Every merged frame's record (time, odometry pose, candidate, stage wall times) is a row of a
:class:`FrameTable`, whose older rows live in a scratch file (bounded RAM; the run's outputs read them
all at the end).
"""

from __future__ import annotations

from bisect import bisect_right
from dataclasses import dataclass

import numpy as np

from mmwave_slam.backend.kinematics import compose_increments, relative_pose, wrap_angle
from mmwave_slam.backend.spill_rows import SpillRows
from mmwave_slam.configs.robot import Strict
from mmwave_slam.frontend.icp import IcpStep
from mmwave_slam.frontend.scan import MergedScan
from mmwave_slam.io.events import LaserScan, OdometryPose
from pydantic import Field


class PoseOdometryConfig(Strict):
    """Noise of odometry read as poses from a log (no wheel rates to propagate)."""

    translation_variance: float = Field(0.01, gt=0, description="m^2 per m travelled")
    rotation_variance: float = Field(0.01, gt=0, description="rad^2 per rad turned")
    rotation_per_metre: float = Field(0.001, ge=0, description="rad^2 of yaw per m travelled")
    # 0 = the earlier model; a rotation in place then has only floor_variance of translation (1 mm),
    # which made iSAM2's Cholesky indeterminate on Intel-as-radar (docs/backend.md "Graph update failures")
    translation_per_radian: float = Field(0.0, ge=0, description="m^2 of translation per rad turned "
                                          "(Thrun et al. 2005 sect. 5.4 alpha_2; gmapping's rotation-to-translation term)")
    floor_variance: float = Field(1e-6, gt=0, description="m^2 / rad^2 on every diagonal entry")
    max_hold: float = Field(0.5, ge=0, description="s a query may extrapolate past the last pose (held)")


class PoseOdometry:
    """Dead reckoning read as poses (``odom`` frame) with the :class:`WheelOdometry` interface.

    Poses are interpolated linearly in time (yaw unwrapped); after the last pose it is held for
    ``max_hold`` s. Poses not after the previous one or not finite are dropped and counted.
    """

    def __init__(self, config: PoseOdometryConfig | None = None):
        self.config = config or PoseOdometryConfig()
        self.dropped: dict[str, int] = {"not_after_previous": 0, "non_finite": 0}
        self._t: list[float] = []
        self._p: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self._t)

    @property
    def t_start(self) -> float:
        self._require()
        return self._t[0]

    @property
    def t_end(self) -> float:
        self._require()
        return self._t[-1]

    def add(self, msg: OdometryPose) -> bool:
        """Consume one pose; False (counted) when dropped."""
        p = np.array([msg.x, msg.y, msg.yaw], dtype=np.float64)
        if not (np.isfinite(msg.t) and np.isfinite(p).all()):
            self.dropped["non_finite"] += 1
            return False
        if self._t and msg.t <= self._t[-1]:
            self.dropped["not_after_previous"] += 1
            return False
        if self._p:
            p[2] = self._p[-1][2] + wrap_angle(p[2] - self._p[-1][2])
        self._t.append(float(msg.t))
        self._p.append(p)
        return True

    def pose(self, t: float) -> np.ndarray:
        """Pose (x m, y m, yaw rad unwrapped) in ``odom`` at ``t`` (s); ValueError outside the data."""
        self._require()
        if not np.isfinite(t) or t < self._t[0] or t > self._t[-1] + self.config.max_hold:
            raise ValueError(f"no odometry at t={t:.6f} s: poses cover {self._t[0]:.6f}-{self._t[-1]:.6f} s")
        k = bisect_right(self._t, t) - 1
        if k >= len(self._t) - 1:
            return self._p[-1].copy()
        a = (t - self._t[k]) / (self._t[k + 1] - self._t[k])
        return (1 - a) * self._p[k] + a * self._p[k + 1]

    def increment_with_covariance(self, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
        """Increment t0 -> t1 (frame of the pose at t0) and a diagonal covariance growing with the
        path length and the rotation between the poses (frame of the pose at t0)."""
        if t1 < t0:
            raise ValueError(f"increment needs t1 >= t0, got {t0:.6f}, {t1:.6f}")
        p0, p1 = self.pose(t0), self.pose(t1)
        i0, i1 = bisect_right(self._t, t0), bisect_right(self._t, t1)
        path = np.vstack([p0, *self._p[i0:i1], p1])
        dist = float(np.hypot(*np.diff(path[:, :2], axis=0).T).sum())
        turn = float(np.abs(np.diff(path[:, 2])).sum())
        cfg = self.config
        var_xy = cfg.translation_variance * dist + cfg.translation_per_radian * turn + cfg.floor_variance
        var_yaw = cfg.rotation_variance * turn + cfg.rotation_per_metre * dist + cfg.floor_variance
        return relative_pose(p0, p1), np.diag([var_xy, var_xy, var_yaw])

    def _require(self) -> None:
        if not self._t:
            raise ValueError("no odometry pose received yet")


@dataclass(eq=False)
class Candidate:
    """A keyframe candidate: index, time (s), odometry pose in ``odom`` and its scan (base_link);
    for index > 0 the odometry increment + covariance and the ICP step from the previous candidate,
    and ``wheel_scale``: the wheel translation scale and its variance (k_t, var k_t) the increment
    was calibrated with ((1, 0): not yet calibrated; None: not known, e.g. an older frontend cache)."""

    index: int
    t: float
    odom: np.ndarray
    scan: MergedScan
    wheel_delta: np.ndarray | None = None
    wheel_covariance: np.ndarray | None = None
    icp: IcpStep | None = None
    wheel_scale: tuple[float, float] | None = None


def compose_with_covariance(d1, c1, d2, c2) -> tuple[np.ndarray, np.ndarray]:
    """Increment ``d1`` then ``d2`` (each in the frame of its own start) -> the whole increment and
    its first-order covariance, all in the frame of the first start (m, rad)."""
    d1, d2 = np.asarray(d1, dtype=np.float64), np.asarray(d2, dtype=np.float64)
    c, s = np.cos(d1[2]), np.sin(d1[2])
    out = compose_increments(d2[None, :], d1)[-1]
    j1 = np.array([[1.0, 0.0, -s * d2[0] - c * d2[1]], [0.0, 1.0, c * d2[0] - s * d2[1]], [0.0, 0.0, 1.0]])
    j2 = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return out, j1 @ np.asarray(c1) @ j1.T + j2 @ np.asarray(c2) @ j2.T


def applied_step(step: IcpStep, fused_poses: bool) -> np.ndarray:
    """The increment the ICP odometry actually moved its pose (and placed the scan in its map) by:
    the wheel-fused step when ``fused_poses`` (``frontend.icp.fuse_with_wheels``) or the step failed
    (then ``fused`` is the wheel increment), the registration's ``delta`` otherwise."""
    return step.fused if (fused_poses or not step.ok) else step.delta


def span_scale(candidates: list[Candidate]) -> tuple[float, float] | None:
    """The wheel scale (k_t, var k_t) the increments from ``candidates[0]`` to ``candidates[-1]`` were
    calibrated with: the steps' common one, None when they differ (the scale changed within the span)
    or one is not known."""
    scales = {c.wheel_scale for c in candidates[1:]}
    return scales.pop() if len(scales) == 1 else None


def chain_steps(candidates: list[Candidate]) -> tuple[np.ndarray, np.ndarray, IcpStep | None]:
    """The wheel increment/covariance from ``candidates[0]`` to ``candidates[-1]`` composed over
    the intermediate steps, and one ICP step for the whole span (ok only when every step was ok;
    the reason of the first failure otherwise; None when any step has no ICP).

    The span's ICP increment composes the steps' registration ``delta``s. A ``delta`` is measured
    from the pose where the ICP odometry put the previous scan, so the deltas chain into the
    registration's own relative pose only with ``frontend.icp.fuse_with_wheels: false`` (the
    default): with fusion on that pose is wheel-fused and the raw chain loses every correction
    (corridor 200 s: 1.73 m ATE), while the graph's wheel factor fuses the wheels again
    (docs/pipeline.md "Known limits")."""
    wd, wc = np.zeros(3), np.zeros((3, 3))
    idelta, icov = np.zeros(3), np.zeros((3, 3))
    fd, fc = np.zeros(3), np.zeros((3, 3))
    ok, reason, steps, missing = True, "", [], False
    for cand in candidates[1:]:
        wd, wc = compose_with_covariance(wd, wc, cand.wheel_delta, cand.wheel_covariance)
        if cand.icp is None or missing:
            missing = True
            continue
        steps.append(cand.icp)
        if ok and not cand.icp.ok:
            ok, reason = False, cand.icp.reason
        idelta, icov = compose_with_covariance(idelta, icov, cand.icp.delta, cand.icp.covariance)
        fd, fc = compose_with_covariance(fd, fc, cand.icp.fused, cand.icp.fused_covariance)
    if missing or not steps:
        return wd, wc, None
    if len(steps) == 1:
        return wd, wc, steps[0]
    wd = wd.copy()
    wd[2] = wrap_angle(wd[2])
    step = IcpStep(steps[0].t0, steps[-1].t1, ok, reason, idelta, icov, wd, fd, fc,
                   min(s.n_points for s in steps), min(s.n_correspondences for s in steps),
                   min(s.inlier_ratio for s in steps), max(s.mahalanobis2 for s in steps))
    return wd, wc, step


def laser_to_scan(scan: LaserScan, mount: np.ndarray, window: tuple[float, float]) -> MergedScan:
    """A planar laser scan -> MergedScan in ``base_link`` (``mount`` 4 x 4 base_link <- laser; ranges
    outside ``window`` m, NaN and inf are no-return beams). Radar index -1, Doppler/SNR NaN."""
    r = np.asarray(scan.ranges, dtype=np.float64)
    ok = np.isfinite(r) & (r >= window[0]) & (r <= window[1])
    ang = scan.angle_min + scan.angle_increment * np.flatnonzero(ok)
    local = np.column_stack([r[ok] * np.cos(ang), r[ok] * np.sin(ang), np.zeros(ok.sum())])
    pts = local @ mount[:3, :3].T + mount[:3, 3]
    n = len(pts)
    return MergedScan(scan.t, pts, np.broadcast_to(mount[:3, 3], (n, 3)).copy(), np.full(n, -1, dtype=int),
                      np.full(n, np.nan), np.full(n, np.nan))


@dataclass(eq=False)
class FrameRecord:
    """One merged frame (radar merge period or laser scan): time (s), odometry pose in ``odom``
    (None when the odometry could not give it), the candidate it went into, and stage wall times
    (ms) spent on it."""

    t: float
    odom: np.ndarray | None
    candidate: int
    latency: dict[str, float]


#: stage columns of a :class:`FrameTable` (declared and added on first use together)
MAX_STAGES = 8
_T, _ODOM, _CAND, _MS = 0, slice(1, 4), 4, 5     # a frame row: t, odom x/y/yaw, candidate, ms per stage


class FrameTable:
    """The merged frames of a run as float64 rows of a :class:`~mmwave_slam.backend.spill_rows.SpillRows`
    (8 bytes a value: time s, odometry pose in ``odom`` (NaN row = None), candidate index, stage wall
    times ms, ``5 + max_stages`` values a frame), so the newest ``chunk`` .. ``2 chunk`` rows are in RAM
    and the older ones in a scratch file. ``stages`` are the first stage columns; a stage booked that is
    not among them takes the next free column (ValueError past ``max_stages``). Stage times are added
    only to frames still in RAM (:meth:`add_ms`: the pipeline books a frame's graph / loop time at most
    a few candidates after it); :meth:`last_of` searches those first. ``t``, ``odom`` and
    :meth:`latency_ms` read every row (end of run). Indexing or iterating yields :class:`FrameRecord`
    copies (``latency`` a fresh dict of the stages booked so far)."""

    def __init__(self, stages: tuple[str, ...] = (), chunk: int = 1024, max_stages: int = MAX_STAGES) -> None:
        if len(set(stages)) != len(stages) or len(stages) > max_stages:
            raise ValueError(f"stages must be distinct and at most max_stages={max_stages}, got {stages}")
        self.stages: dict[str, int] = {s: i for i, s in enumerate(stages)}
        self.max_stages = max_stages
        self._rows = SpillRows(_MS + max_stages, chunk, prefix="mmwave-frames-")
        self._sorted = True    # candidate column non-decreasing (as the frontend appends): last_of stays in RAM
        self._last_candidate = 0

    @classmethod
    def of(cls, frames, stages: tuple[str, ...] = (), chunk: int | None = None) -> FrameTable:
        """A table of ``frames`` (FrameRecords or another table); by default all of them in RAM
        (``chunk`` = their number), so a replay can book graph / loop time to any of them."""
        out = cls(stages, max(len(frames), 1) if chunk is None else chunk)
        for f in frames:
            out.append(f)
        return out

    def __len__(self) -> int:
        return len(self._rows)

    def append(self, rec: FrameRecord) -> int:
        """Add a frame; its row index."""
        row = [rec.t, *(rec.odom if rec.odom is not None else (np.nan,) * 3), rec.candidate] + [0.0] * self.max_stages
        for stage, ms in rec.latency.items():
            row[_MS + self._column(stage)] += ms
        if len(self._rows) and rec.candidate < self._last_candidate:
            self._sorted = False
        self._last_candidate = rec.candidate
        return self._rows.append(row)

    def add_ms(self, row: int, stage: str, ms: float) -> None:
        """Add ``ms`` (wall ms) to ``stage`` of frame ``row`` (a frame still in RAM: ValueError once it
        went to the scratch file)."""
        rows = self._rows
        n = len(rows)
        if not -n <= row < n:
            raise IndexError(f"frame row {row} of {n}")
        row %= n
        if row < rows.ram_base:
            raise ValueError(f"frame row {row} is already on disk (rows < {rows.ram_base}); stage times can "
                             f"only be added to the newest {rows.chunk} .. {2 * rows.chunk} frames")
        rows.recent()[row - rows.ram_base, _MS + self._column(stage)] += ms

    def last_of(self, candidate: int) -> int | None:
        """Row of the last frame that went into ``candidate``, or None (the rows in RAM only, unless
        ``candidate`` is older than them)."""
        rows = self._rows
        recent = rows.recent()
        hit = np.flatnonzero(recent[:, _CAND] == candidate)
        if hit.size:
            return rows.ram_base + int(hit[-1])
        if self._sorted and (len(recent) == 0 or candidate > recent[0, _CAND]):
            return None
        for c in range(rows.ram_base // rows.chunk - 1, -1, -1):
            hit = np.flatnonzero(rows.chunk_rows(c)[:, _CAND] == candidate)
            if hit.size:
                return c * rows.chunk + int(hit[-1])
        return None

    @property
    def t(self) -> np.ndarray:
        return self._rows.array()[:, _T]

    @property
    def odom(self) -> np.ndarray:
        """(N, 3) odometry poses, NaN rows where there was none."""
        return self._rows.array()[:, _ODOM]

    def latency_ms(self, stage: str) -> np.ndarray:
        """Wall ms of ``stage`` per frame (zeros for a stage never booked)."""
        col = self.stages.get(stage)
        return self._rows.array()[:, _MS + col] if col is not None else np.zeros(len(self))

    def latency_summary(self, stages: tuple[str, ...]) -> dict[str, dict[str, float]]:
        """p50 / p95 / p99 / max / mean wall ms per frame of each of ``stages`` and of their sum ("total")."""
        rows = {s: self.latency_ms(s) for s in stages}
        if stages and rows[stages[0]].size:
            rows["total"] = sum(rows[s] for s in stages)
        out: dict[str, dict[str, float]] = {}
        for stage, ms in rows.items():
            if ms.size == 0:
                out[stage] = {"frames": 0}
                continue
            p = np.percentile(ms, [50, 95, 99])
            out[stage] = {"frames": int(ms.size), "p50_ms": float(p[0]), "p95_ms": float(p[1]),
                          "p99_ms": float(p[2]), "max_ms": float(ms.max()), "mean_ms": float(ms.mean())}
        return out

    def nbytes(self) -> int:
        """Bytes in RAM (the scratch file's rows are not)."""
        return self._rows.nbytes

    def close(self) -> None:
        """Delete the scratch file (the spilled frames are gone afterwards)."""
        self._rows.close()

    def _column(self, stage: str) -> int:
        col = self.stages.get(stage)
        if col is None:
            if len(self.stages) == self.max_stages:
                raise ValueError(f"frame table has no free stage column for {stage!r} "
                                 f"(max_stages={self.max_stages}: {list(self.stages)})")
            col = self.stages[stage] = len(self.stages)
        return col

    def _record(self, r: np.ndarray) -> FrameRecord:
        odom = None if np.isnan(r[1]) else r[_ODOM].copy()
        return FrameRecord(float(r[_T]), odom, int(r[_CAND]), {s: float(r[_MS + c]) for s, c in self.stages.items()})

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self._record(self._rows.row(i)) for i in range(*index.indices(len(self)))]
        return self._record(self._rows.row(index))

    def __iter__(self):
        rows = self._rows
        for c in range(rows.ram_base // rows.chunk):
            for r in rows.chunk_rows(c):
                yield self._record(r)
        for r in rows.recent().copy():
            yield self._record(r)
