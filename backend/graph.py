"""The online pose graph: gtsam iSAM2 over keyframe poses (``gtsam.Pose2``, keys 0, 1, ...).

Factors: a prior on the first pose (gauge), ``BetweenFactorPose2`` for wheel odometry, ICP
odometry, Doppler increments, loop closures (loops behind a robust kernel) and the fused
node-to-node "odometry" edges of the reduced graph (backend/reduced_graph.py). Measurements are
``(dx m, dy m, dyaw rad)`` of pose j in the frame of pose i with a 3 x 3 covariance *in the frame
of pose i* (the convention of ``WheelOdometry.increment_with_covariance`` and ``IcpStep``); they
are rotated into gtsam's tangent (frame of pose j, order x, y, yaw) here.

Everything queued with :meth:`PoseGraph.add_pose`, :meth:`add_between` and
:meth:`remove_factor` enters iSAM2 in the next :meth:`update` (one per keyframe). Each factor
gets a stable id; its iSAM2 slot comes from ``ISAM2Result.getNewFactorsIndices()`` and removal
goes through ``removeFactorIndices``.

An update is transactional: when iSAM2 throws (``IndeterminateLinearSystem`` and other gtsam
errors surface as RuntimeError / ValueError) everything queued for it is discarded, iSAM2 is
rebuilt from the committed factors at their linearization point (gtsam cannot undo a half-done
update; the estimate is re-solved there, equal to the previous one when that had converged), the
failure is counted in :attr:`PoseGraph.update_failures` and :class:`GraphUpdateError`
is raised; the graph then equals the graph before the call and takes the next update. Any other
exception escaping the update (KeyboardInterrupt, an error in a patched hook) is rolled back the
same way and re-raised unchanged: a half-done update must never stay behind, or iSAM2 keeps the
new key while it is still queued and every later update fails with "key already exists".

Memory: Python objects are kept only for what the graph holds. A factor's record lives while it is
queued or in iSAM2; one removed for good keeps only a spilled row (backend/factor_log.py;
:attr:`PoseGraph.records` still gives every id). Update times and the committed poses' initial
guesses are rows of :class:`~mmwave_slam.backend.spill_rows.SpillRows` tables (the keys stay a
list: one per pose); so RAM grows with the poses and factors in the graph, not with the updates or the
factors replaced (the reduced graph fuses an edge per attached keyframe).
"""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path

import gtsam
import numpy as np

from mmwave_slam.backend.config import GraphConfig, OptimizeConfig
from mmwave_slam.backend.factor_log import KINDS, FactorLog, FactorRecord
from mmwave_slam.backend.g2o import write_g2o
from mmwave_slam.backend.kinematics import tangent_covariance
from mmwave_slam.backend.optimize import OptimizeResult, optimize_graph
from mmwave_slam.backend.row_views import FloatColumn
from mmwave_slam.backend.spill_rows import SpillRows

MAX_FAILURES_KEPT = 50   # failure messages kept in PoseGraph.failures (all are counted)


class GraphUpdateError(RuntimeError):
    """An iSAM2 update failed and was rolled back: ``reason`` (gtsam's error, first line), the
    pose ``keys`` and factor ``kinds`` that were discarded."""

    def __init__(self, reason: str, keys: tuple[int, ...], kinds: tuple[str, ...]):
        super().__init__(f"iSAM2 update failed and was rolled back (discarded poses {list(keys)}, "
                         f"factors {list(kinds)}): {reason}")
        self.reason, self.keys, self.kinds = reason, keys, kinds


def pose2(p) -> gtsam.Pose2:
    """(x, y, yaw) -> gtsam.Pose2."""
    return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


def as_array(p: gtsam.Pose2) -> np.ndarray:
    """gtsam.Pose2 -> (x, y, yaw) array."""
    return np.array([p.x(), p.y(), p.theta()])


def _check_covariance(cov, what: str) -> np.ndarray:
    cov = np.asarray(cov, dtype=np.float64)
    if cov.shape != (3, 3):
        raise ValueError(f"{what}: covariance must be a 3 x 3 matrix, got shape {cov.shape}")
    if not np.all(np.isfinite(cov)):
        raise ValueError(f"{what}: covariance has non-finite entries {cov.tolist()}")
    cov = 0.5 * (cov + cov.T)
    if np.linalg.eigvalsh(cov)[0] <= 0:
        raise ValueError(f"{what}: covariance is not positive definite (eigenvalues {np.linalg.eigvalsh(cov)})")
    return cov


class PoseGraph:
    """gtsam.ISAM2 with factor bookkeeping, per-update timing and a g2o / batch LM exit."""

    def __init__(self, config: GraphConfig | None = None, chunk: int = 4096):
        self.config = cfg = config or GraphConfig()
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(cfg.relinearize_threshold)
        params.relinearizeSkip = cfg.relinearize_skip
        params.setFactorization(cfg.factorization.upper())
        params.findUnusedFactorSlots = True     # a removed factor's slot is reused: no slot per fused edge
        self.isam = gtsam.ISAM2(params)
        self._log = FactorLog(chunk)                # factor records (rows spill ``chunk`` at a time)
        self._update_s = SpillRows(1, chunk, prefix="mmwave-updates-")
        self._update_view = FloatColumn(self._update_s)
        self.update_failures: Counter = Counter()   # rolled-back updates by reason (first line of gtsam's error)
        self.failures: list[str] = []               # their messages (the first MAX_FAILURES_KEPT)
        self._params = params
        self._pending: dict[int, np.ndarray] = {}   # queued pose key -> initial guess (x, y, yaw)
        self._initial = SpillRows(3, chunk, prefix="mmwave-initial-")   # initial guess of committed key _keys[i], row i
        self._new_values = gtsam.Values()
        self._new_factors: list[FactorRecord] = []
        self._remove: list[FactorRecord] = []
        self._keys: list[int] = []                  # pose keys in insertion order (committed, then queued)
        self._estimate: gtsam.Values | None = None
        self._poses: np.ndarray | None = None
        self._latest: np.ndarray | None = None

    # --- building ----------------------------------------------------------------------------

    def add_pose(self, key: int, initial) -> None:
        """Queue a new pose ``key`` with its initial guess (x, y, yaw) in ``map``; the first one gets
        the gauge prior (``config.prior_sigmas``). Raises ValueError for a key already present."""
        key = int(key)
        if self.has_key(key):
            raise ValueError(f"pose {key} is already in the graph")
        guess = np.asarray(initial, dtype=np.float64)
        if guess.shape != (3,) or not np.all(np.isfinite(guess)):
            raise ValueError(f"pose {key}: initial guess must be 3 finite numbers, got {initial}")
        self._pending[key] = guess
        self._keys.append(key)
        self._new_values.insert(key, pose2(guess))
        if len(self._keys) == 1:
            cov = np.diag(np.square(self.config.prior_sigmas))
            model = gtsam.noiseModel.Gaussian.Covariance(cov)
            factor = gtsam.PriorFactorPose2(key, pose2(guess), model)
            self._queue("prior", (key,), guess, cov, False, factor, factor)

    def add_between(self, i: int, j: int, delta, covariance, kind: str = "wheel",
                    robust: bool | None = None) -> int:
        """Queue pose ``j`` measured as ``delta`` (x, y, yaw) in the frame of pose ``i``.

        ``covariance`` is 3 x 3 in the frame of pose ``i`` (m^2, m rad, rad^2); the configured
        ``odometry_sigma_floor`` is added for odometry kinds. ``robust`` defaults to True for
        loops (``config.loop_kernel``). Returns the factor id. Raises ValueError on bad input.
        """
        if kind not in KINDS[1:]:
            raise ValueError(f"unknown factor kind '{kind}' (allowed: {', '.join(KINDS[1:])})")
        for key in (i, j):
            if not self.has_key(int(key)):
                raise ValueError(f"{kind} factor {i}->{j}: pose {key} was never added")
        delta = np.asarray(delta, dtype=np.float64)
        if delta.shape != (3,) or not np.all(np.isfinite(delta)):
            raise ValueError(f"{kind} factor {i}->{j}: measurement must be 3 finite numbers, got {delta}")
        cov = np.asarray(covariance, dtype=np.float64)
        if kind != "loop":
            cov = cov + np.diag(np.square(self.config.odometry_sigma_floor))
        cov = _check_covariance(tangent_covariance(delta, cov), f"{kind} factor {i}->{j}")
        gaussian = gtsam.noiseModel.Gaussian.Covariance(cov)
        robust = (kind == "loop") if robust is None else robust
        model = self._robust(gaussian) if robust else gaussian
        factor = gtsam.BetweenFactorPose2(int(i), int(j), pose2(delta), model)
        plain = factor if not robust else gtsam.BetweenFactorPose2(int(i), int(j), pose2(delta), gaussian)
        return self._queue(kind, (int(i), int(j)), delta, cov, robust, factor, plain)

    def remove_factor(self, factor_id: int) -> None:
        """Remove a factor: at once if not yet in iSAM2, else through ``removeFactorIndices`` in
        the next :meth:`update`. Raises ValueError for an unknown or already removed id, or a prior."""
        rec = self._log.get(factor_id)
        if rec is None or not rec.active:
            raise ValueError(f"no active factor with id {factor_id}")
        if rec.kind == "prior":
            raise ValueError("the gauge prior cannot be removed")
        rec.active = False
        if rec.slot is None:
            self._new_factors.remove(rec)
            self._log.drop(rec)
        else:
            self._remove.append(rec)

    def update(self, extra_iterations: int = 0) -> gtsam.ISAM2Result:
        """One iSAM2 update with everything queued (plus ``extra_iterations`` empty updates); the
        wall time of the update and of the latest pose's estimate is kept in :attr:`update_seconds`.
        Raises :class:`GraphUpdateError` after rolling the update back (see the module docstring)."""
        graph = gtsam.NonlinearFactorGraph()
        for rec in self._new_factors:
            graph.add(rec.factor)
        start = time.perf_counter()
        try:
            result = self.isam.update(graph, self._new_values, [r.slot for r in self._remove])
            for _ in range(extra_iterations):
                self.isam.update()
            latest = as_array(self.isam.calculateEstimatePose2(self._keys[-1])) if self._keys else None
        except (RuntimeError, ValueError) as exc:
            raise self._rollback(exc) from exc
        except BaseException as exc:   # anything else (an interrupt, a bug in a caller's hook): undo, re-raise as is
            self._rollback(exc)
            raise
        self._latest = latest
        self._update_s.append((time.perf_counter() - start,))
        for rec, slot in zip(self._new_factors, result.getNewFactorsIndices()):
            rec.slot = int(slot)
        for rec in self._remove:   # out of iSAM2 for good and never read again: only its row stays
            self._log.drop(rec)
        for key in self._keys[len(self._initial):]:
            self._initial.append(self._pending[key])
        self._pending = {}
        self._new_factors, self._remove, self._new_values = [], [], gtsam.Values()
        self._estimate, self._poses = None, None
        return result

    def discard_pending(self) -> tuple[tuple[int, ...], tuple[str, ...]]:
        """Drop everything queued since the last update (new poses and factors are forgotten,
        queued removals undone); returns the discarded pose keys and factor kinds."""
        keys = tuple(int(k) for k in self._new_values.keys())
        kinds = tuple(rec.kind for rec in self._new_factors)
        for rec in self._new_factors:
            self._log.drop(rec)
        for rec in self._remove:
            rec.active = True
        del self._keys[len(self._initial):]     # the queued keys are the newest ones
        self._pending = {}
        self._new_factors, self._remove, self._new_values = [], [], gtsam.Values()
        return keys, kinds

    # --- reading -----------------------------------------------------------------------------

    @property
    def keys(self) -> list[int]:
        """Pose keys in insertion order (including queued ones)."""
        return list(self._keys)

    @property
    def records(self):
        """Every factor ever queued, by id (a read-only sequence of :class:`FactorRecord`): the live
        record while the factor is queued or in iSAM2, else one rebuilt from its spilled row
        (``factor``, ``gaussian``, ``slot`` None, ``active`` False; backend/factor_log.py)."""
        return self._log.records

    @property
    def update_seconds(self) -> FloatColumn:
        """Wall time (s) of every :meth:`update`, in order (a read-only sequence; ``np.asarray`` reads it)."""
        return self._update_view

    def has_key(self, key: int) -> bool:
        """Whether pose ``key`` is in the graph (committed or queued)."""
        return key in self._pending or bool(self.isam.valueExists(key))

    @property
    def latest(self) -> np.ndarray:
        """The newest pose (x, y, yaw) in ``map`` after the last update (no full estimate)."""
        if self._latest is None:
            raise ValueError("the graph has not been updated yet")
        return self._latest.copy()

    def estimate(self) -> gtsam.Values:
        """All poses (cached until the next update)."""
        if self._estimate is None:
            self._estimate = self.isam.calculateEstimate()
        return self._estimate

    def pose(self, key: int) -> np.ndarray:
        """One pose (x, y, yaw) from the iSAM2 estimate."""
        return as_array(self.isam.calculateEstimatePose2(int(key)))

    def poses(self) -> np.ndarray:
        """(N, 3) poses of the updated keys in insertion order."""
        if self._poses is None:
            values = self.estimate()
            self._poses = np.asarray(gtsam.utilities.extractPose2(values), dtype=np.float64).reshape(-1, 3)
            if list(values.keys()) != self._keys[: len(self._poses)]:   # keys not 0, 1, ... in order
                self._poses = np.array([as_array(values.atPose2(k)) for k in self._keys if values.exists(k)])
        return self._poses.copy()

    def marginal_covariance(self, key: int, world: bool = False) -> np.ndarray:
        """3 x 3 marginal covariance of pose ``key``: in its own frame (gtsam tangent, x, y, yaw) or,
        with ``world``, with x, y rotated into ``map``."""
        cov = np.asarray(self.isam.marginalCovariance(int(key)))
        if world:
            yaw = self.pose(key)[2]
            rot = np.eye(3)
            rot[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
            cov = rot @ cov @ rot.T
        return cov

    def factor_chi2(self, factor_id: int, values: gtsam.Values | None = None) -> float:
        """Squared Mahalanobis residual of a factor's Gaussian part at ``values`` (default: now)."""
        values = self.estimate() if values is None else values
        rec = self._log.get(factor_id)
        if rec is None or rec.gaussian is None:
            raise ValueError(f"factor {factor_id} is not in the graph")
        return 2.0 * float(rec.gaussian.error(values))

    @property
    def factor_count(self) -> int:
        """Factors queued or held (queued removals still counted until the next update); O(1)."""
        return len(self._log.live)

    def factors(self, kind: str | None = None) -> list[FactorRecord]:
        """Active factors (optionally of one kind) in insertion order."""
        return [r for r in self._log.live.values() if r.active and (kind is None or r.kind == kind)]

    def nonlinear_graph(self, robust: bool = True) -> gtsam.NonlinearFactorGraph:
        """The active factors as a batch graph (robust models kept or replaced by their Gaussian)."""
        graph = gtsam.NonlinearFactorGraph()
        for rec in self.factors():
            graph.add(rec.factor if robust else rec.gaussian)
        return graph

    def to_g2o(self, path: str | Path) -> None:
        """Write the current estimate and the Gaussian part of every active between factor (g2o)."""
        write_g2o(self.nonlinear_graph(robust=False), self.estimate(), path)

    def batch_optimize(self, config: OptimizeConfig | None = None, robust: bool = True) -> OptimizeResult:
        """Re-optimize every active between factor from the current estimate with
        :func:`~mmwave_slam.backend.optimize.optimize_graph` (batch LM by default; pose 0 is held
        at its current value by its anchor). Returns the result with the poses in ``.values``."""
        graph = gtsam.NonlinearFactorGraph()
        for rec in self.factors():
            if rec.kind != "prior":
                graph.add(rec.factor if robust else rec.gaussian)
        return optimize_graph(graph, self.estimate(), init="file", config=config)

    def timing(self) -> dict[str, float]:
        """Update wall time statistics in ms: count, p50, p99, max."""
        ms = np.asarray(self.update_seconds) * 1e3
        if ms.size == 0:
            return {"updates": 0, "p50_ms": float("nan"), "p99_ms": float("nan"), "max_ms": float("nan")}
        return {"updates": int(ms.size), "p50_ms": float(np.percentile(ms, 50)),
                "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max())}

    # --- internals ---------------------------------------------------------------------------

    def _robust(self, gaussian) -> gtsam.noiseModel.Base:
        cfg = self.config
        if cfg.loop_kernel == "none":
            return gaussian
        est = gtsam.noiseModel.mEstimator
        kernel = (est.Huber if cfg.loop_kernel == "huber" else est.Cauchy).Create(cfg.loop_kernel_scale)
        return gtsam.noiseModel.Robust.Create(kernel, gaussian)

    def _rollback(self, exc: Exception) -> GraphUpdateError:
        """Undo a failed update: discard the queue, rebuild iSAM2 from the committed factors at the
        old linearization point, count the failure; returns the error to raise."""
        reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        try:
            theta = self.isam.getLinearizationPoint()
        except RuntimeError:
            theta = gtsam.Values()
        keys, kinds = self.discard_pending()
        values = gtsam.Values()
        for i, key in enumerate(self._keys):
            values.insert(key, theta.atPose2(key) if theta.exists(key) else pose2(self._initial.row(i)))
        committed = [rec for rec in self._log.live.values() if rec.active and rec.slot is not None]
        graph = gtsam.NonlinearFactorGraph()
        for rec in committed:
            graph.add(rec.factor)
        self.isam = gtsam.ISAM2(self._params)
        result = self.isam.update(graph, values)
        for rec, slot in zip(committed, result.getNewFactorsIndices()):
            rec.slot = int(slot)
        self._latest = as_array(self.isam.calculateEstimatePose2(self._keys[-1])) if self._keys else None
        self._estimate, self._poses = None, None
        error = GraphUpdateError(reason, keys, kinds)
        self.update_failures[reason] += 1
        if len(self.failures) < MAX_FAILURES_KEPT:
            self.failures.append(str(error))
        return error

    def _queue(self, kind, keys, measured, cov, robust, factor, gaussian) -> int:
        rec = self._log.add(kind, keys, measured, cov, robust, factor, gaussian)
        self._new_factors.append(rec)
        return rec.id
