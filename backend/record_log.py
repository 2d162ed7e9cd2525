"""Per-candidate and per-keyframe records of a run, old ones kept as float64 rows on disk.

The pipeline keeps every :class:`~mmwave_slam.backend.candidates.Candidate` (``frontend.npz``, the ICP
odometry trajectory) and every :class:`~mmwave_slam.backend.graph_backend.KeyframeUpdate` (the run's
outputs and reports) to the end, but the online pipeline reads only the newest few again. A
:class:`CandidateLog` / :class:`UpdateLog` is a list-like sequence of them: the newest ``keep`` stay the
objects they were; an older one becomes one row of float64 columns in a
:class:`~mmwave_slam.backend.spill_rows.SpillRows` (the newest ``chunk`` .. ``2 chunk`` rows in RAM,
older ones in a scratch file; Python objects with small numpy arrays cost ~1.5 kB a candidate and its
ICP step, a row 424 bytes; an update ~0.6 kB, a row 400 bytes). An ICP step's failure reason is a small
integer code in the row (the distinct reasons are few). Reading an old item builds an equal object again
(the same numbers, bit for bit): a Candidate without its scan (a candidate whose scan is still in memory
is never compacted), an update whose ``keyframe`` carries key, time, odometry pose and path length (no
scan), whose ``icp`` is the step its candidate carried or, for a step composed over several candidates,
the update's own step from its row, and whose ``loops`` are the same LoopRecord objects (kept in a dict
by row, only for updates that have any). Mutating a rebuilt object does not change the log.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Callable, Generic, Iterator, TypeVar

import numpy as np

from mmwave_slam.backend.candidates import Candidate
from mmwave_slam.backend.keyframes import Keyframe
from mmwave_slam.backend.spill_rows import SpillRows
from mmwave_slam.frontend.icp import IcpStep

T = TypeVar("T")
DEFAULT_KEEP = 64   # newest items kept as objects: > pipeline.keyframe_lag + the loop closer's windows
_STEP = tuple((f"icp_{n}", w) for n, w in (
    ("t0", 1), ("t1", 1), ("ok", 1), ("delta", 3), ("covariance", 9), ("wheel_delta", 3), ("fused", 3),
    ("fused_covariance", 9), ("n_points", 1), ("n_correspondences", 1), ("inlier_ratio", 1), ("mahalanobis2", 1)))
_CAND = (("t", 1), ("odom", 3), ("has_step", 1), ("wheel_delta", 3), ("wheel_covariance", 9), ("has_icp", 1),
         ("icp_reason", 1), ("wheel_scale", 2)) + _STEP    # wheel_scale NaN: not known
# own: 0 = the update's step is its candidate's, 1 = it is None, 2 = its own step (the icp_ columns)
_UPD = (("key", 1), ("candidate", 1), ("t", 1), ("pose", 3), ("odom", 3), ("travelled", 1), ("graph_ms", 1),
        ("loop_ms", 1), ("graph_updates", 1), ("graph_nodes", 1), ("own", 1), ("icp_reason", 1)) + _STEP


def _layout(spec) -> dict[str, slice]:
    out, pos = {}, 0
    for name, width in spec:
        out[name] = slice(pos, pos + width)
        pos += width
    return out


class _Log(Generic[T]):
    """Items 0..n-1: rows ``< len(self._rows)`` compacted, the rest objects (oldest first)."""

    SPEC: tuple = ()

    def __init__(self, keep: int = DEFAULT_KEEP, chunk: int = 256):
        if keep < 1 or chunk < 1:
            raise ValueError(f"keep and chunk must be >= 1, got {keep}, {chunk}")
        self.keep = keep
        self._cols = _layout(self.SPEC)
        self._rows = SpillRows(sum(w for _, w in self.SPEC), chunk, prefix="mmwave-records-")
        self._reason_code: dict[str, int] = {"": 0}     # ICP step reason -> code in the rows
        self._reasons: list[str] = [""]                 # code -> reason
        self._objects: deque[T] = deque()
        self._lock = threading.Lock()   # the graph worker reads while the frame path appends

    @property
    def _n_rows(self) -> int:
        """Items compacted into rows."""
        return len(self._rows)

    def __len__(self) -> int:
        return len(self._rows) + len(self._objects)

    def __bool__(self) -> bool:
        return len(self) > 0

    def append(self, item: T) -> None:
        with self._lock:
            self._objects.append(item)
            while len(self._objects) > self.keep and self._compactable(self._objects[0]):
                self._put(self._row(self._objects.popleft()))

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        with self._lock:
            n = len(self)
            if not -n <= index < n:
                raise IndexError(index)
            index %= n
            if index >= self._n_rows:
                return self._objects[index - self._n_rows]
            r = self._rows.row(index)
        row = {k: r[s] for k, s in self._cols.items()}
        return self._build(index, row)

    def __iter__(self) -> Iterator[T]:
        with self._lock:
            rows, objects = self._n_rows, list(self._objects)
        for i in range(rows):
            yield self[i]
        yield from objects

    def recent(self, index: int) -> T | None:
        """Item ``index`` when it is still an object (not compacted), else None; never builds one."""
        with self._lock:
            i = index - self._n_rows
            return self._objects[i] if 0 <= i < len(self._objects) else None

    def held(self) -> list[T]:
        """The items still held as objects (the newest, not compacted), oldest first; never builds one."""
        with self._lock:
            return list(self._objects)

    @property
    def nbytes(self) -> int:
        """Bytes of the compacted rows held in RAM (the scratch file's are not)."""
        return self._rows.nbytes

    def close(self) -> None:
        """Delete the scratch file (the compacted items on disk are gone afterwards)."""
        self._rows.close()

    def _put(self, row: np.ndarray) -> None:
        self._rows.append(row)

    def _code(self, reason: str) -> int:
        """The row code of an ICP step reason (a new reason gets the next code)."""
        code = self._reason_code.get(reason)
        if code is None:
            code = self._reason_code[reason] = len(self._reasons)
            self._reasons.append(reason)
        return code

    def _step(self, r: dict[str, np.ndarray]) -> IcpStep:
        """The ICP step of a row's ``icp_`` columns."""
        s = {k[4:]: v for k, v in r.items() if k.startswith("icp_")}
        return IcpStep(float(s["t0"][0]), float(s["t1"][0]), bool(s["ok"][0]), self._reasons[int(s["reason"][0])],
                       s["delta"].copy(), s["covariance"].reshape(3, 3).copy(), s["wheel_delta"].copy(),
                       s["fused"].copy(), s["fused_covariance"].reshape(3, 3).copy(), int(s["n_points"][0]),
                       int(s["n_correspondences"][0]), float(s["inlier_ratio"][0]), float(s["mahalanobis2"][0]))

    # per kind: whether an object may be compacted, its row, and the object of a row
    def _compactable(self, item: T) -> bool:
        return True

    def _row(self, item: T) -> np.ndarray:
        raise NotImplementedError

    def _build(self, index: int, row: dict[str, np.ndarray]) -> T:
        raise NotImplementedError


def _step_row(step: IcpStep | None) -> list:
    if step is None:
        return [0.0] * sum(w for _, w in _STEP)
    return [step.t0, step.t1, float(step.ok), *np.ravel(step.delta), *np.ravel(step.covariance),
            *np.ravel(step.wheel_delta), *np.ravel(step.fused), *np.ravel(step.fused_covariance),
            step.n_points, step.n_correspondences, step.inlier_ratio, step.mahalanobis2]


class CandidateLog(_Log[Candidate]):
    """The frontend's candidates (see the module doc); a candidate is compacted once its scan is None."""

    SPEC = _CAND

    @classmethod
    def of(cls, candidates, keep: int = DEFAULT_KEEP) -> "CandidateLog":
        out = cls(keep)
        for c in candidates:
            out.append(c)
        return out

    def _compactable(self, item: Candidate) -> bool:
        return item.scan is None

    def _row(self, c: Candidate) -> np.ndarray:
        has = c.wheel_delta is not None
        return np.array([c.t, *np.ravel(c.odom), float(has), *(np.ravel(c.wheel_delta) if has else np.zeros(3)),
                         *(np.ravel(c.wheel_covariance) if has else np.zeros(9)), float(c.icp is not None),
                         self._code(c.icp.reason if c.icp is not None else ""),
                         *(c.wheel_scale if c.wheel_scale is not None else (np.nan, np.nan)), *_step_row(c.icp)],
                        dtype=np.float64)

    def _build(self, index: int, r: dict[str, np.ndarray]) -> Candidate:
        step = self._step(r) if r["has_icp"][0] else None
        has = bool(r["has_step"][0])
        return Candidate(index, float(r["t"][0]), r["odom"].copy(), None,
                         r["wheel_delta"].copy() if has else None,
                         r["wheel_covariance"].reshape(3, 3).copy() if has else None, step,
                         None if np.isnan(r["wheel_scale"][0]) else (float(r["wheel_scale"][0]), float(r["wheel_scale"][1])))


class UpdateLog(_Log):  # of KeyframeUpdate (not imported: graph_backend is the caller's side)
    """The pipeline's keyframe updates (see the module doc). ``candidate_icp(index)`` gives the ICP
    step candidate ``index`` carried (the frontend's candidates), so an update's step is not kept twice."""

    SPEC = _UPD

    def __init__(self, candidate_icp: Callable[[int], IcpStep | None], keep: int = DEFAULT_KEEP, chunk: int = 256):
        super().__init__(keep, chunk)
        self._candidate_icp = candidate_icp
        self._loops: dict[int, list] = {}          # row -> the update's LoopRecords (only when any)
        self._is_own: deque[bool] = deque()          # per object: its step is not its candidate's

    def append(self, u) -> None:
        """Add an update (its candidate must still be in the candidates, as when it is delivered)."""
        self._is_own.append(u.icp is not self._candidate_icp(u.candidate))
        super().append(u)

    def _row(self, u) -> np.ndarray:
        row = self._n_rows
        if u.loops:
            self._loops[row] = u.loops
        own = (2 if u.icp is not None else 1) if self._is_own.popleft() else 0
        step = u.icp if own == 2 else None
        kf = u.keyframe
        return np.array([u.key, u.candidate, u.t, *np.ravel(u.pose), *np.ravel(kf.odom), kf.travelled, u.graph_ms,
                         u.loop_ms, u.graph_updates, u.graph_nodes, own, self._code(step.reason if step else ""),
                         *_step_row(step)], dtype=np.float64)

    def _build(self, index: int, r: dict[str, np.ndarray]):
        from mmwave_slam.backend.graph_backend import KeyframeUpdate

        key, cand, t = int(r["key"][0]), int(r["candidate"][0]), float(r["t"][0])
        kf = Keyframe(key, t, r["odom"].copy(), None, float(r["travelled"][0]))
        kf.xy = None    # type: ignore[assignment]  (released, as on the delivered object)
        own = int(r["own"][0])
        icp = self._candidate_icp(cand) if own == 0 else self._step(r) if own == 2 else None
        return KeyframeUpdate(key, cand, t, r["pose"].copy(), kf, icp, self._loops.get(index, []),
                              float(r["graph_ms"][0]), float(r["loop_ms"][0]), int(r["graph_updates"][0]),
                              int(r["graph_nodes"][0]))
