"""Robust linear fit with per-row gates: the solver behind the Doppler ego-velocity (frontend/doppler.py).

``a @ x = b`` (``a`` N x p, p = 1, 2 or 3: speed-only, non-holonomic, lateral or 3-D models) is solved
by least squares on a consensus set seeded either by an a-priori ``x`` (the wheel odometry's) or by
RANSAC over minimal sets (MSAC score); then re-gated, and the covariance and per-row residuals, inlier
and moving flags are formed. Everything after the random draws runs in one compiled kernel
(:func:`_fit_kernel`, ``mmwave_slam.jit``): a merged frame has tens of rows, where numpy's per-call
overhead, not arithmetic, set the cost (the linear algebra: frontend/small_linalg.py). The RANSAC hypotheses stay batched numpy (1 solve in ~2000 on
the corridor) and draw the same random numbers as before. All randomness comes from the generator
passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mmwave_slam.frontend.config import DopplerConfig
from mmwave_slam.frontend.small_linalg import (_SINGULAR, gram_rows, inverse, normal_solve,  # noqa: F401
                                               solve_rows, spread)
from mmwave_slam.frontend.small_linalg import residuals as row_residuals
from mmwave_slam.jit import kernel


# _fit_kernel modes and outcomes (ints: the kernel is compiled)
_SCREEN, _SEED, _HYPOTHESIS = 0, 1, 2
_OK, _FEW_POINTS, _DEGENERATE, _RANSAC, _FEW_INLIERS, _DEGENERATE_INLIERS = 0, 1, 2, 3, 4, 5


@dataclass(frozen=True, eq=False)
class DopplerFit:
    """One Doppler velocity solve.

    ``params``: the solution or None when refused (then ``reason`` says why). For a single radar it
    is the sensor velocity in its own frame (vx, vy[, vz]) m/s; for the base it is (v m/s, w rad/s
    [, v_y m/s]). ``covariance`` matches ``params``. Per input point (N): ``valid`` (finite, non-zero
    range), ``residuals`` measured - predicted v_r (m/s, NaN where invalid or refused), ``inliers``
    and ``moving`` (|residual| above the moving threshold; False when refused).
    """

    params: np.ndarray | None
    covariance: np.ndarray | None
    valid: np.ndarray
    residuals: np.ndarray
    inliers: np.ndarray
    moving: np.ndarray
    reason: str | None = None
    predicted: bool = False      # solved from the a-priori prediction's inliers (no RANSAC)

    @property
    def ok(self) -> bool:
        return self.params is not None

    @property
    def inlier_fraction(self) -> float:
        """Inliers over valid points (0 when there are none)."""
        n = int(self.valid.sum())
        return float(self.inliers.sum()) / n if n else 0.0


def _refuse(n: int, valid: np.ndarray, reason: str) -> DopplerFit:
    z = np.zeros(n, dtype=bool)
    return DopplerFit(None, None, valid, np.full(n, np.nan), z, z.copy(), reason)


@kernel
def _refine(av: np.ndarray, bv: np.ndarray, thr: np.ndarray, sol: np.ndarray, inl: np.ndarray,
            iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """``iterations`` rounds of least squares on the inliers ``inl`` and re-classification at ``thr``
    from the starting solution ``sol``; returns the solution and its inlier mask."""
    for _ in range(iterations):
        if _count(inl) < len(sol):
            break
        sol = solve_rows(av, bv, inl)
        inl = _classify(av, bv, sol, thr)
    return sol, inl


@kernel
def _classify(a: np.ndarray, b: np.ndarray, x: np.ndarray, gate: np.ndarray) -> np.ndarray:
    """``|b - a @ x| < gate`` (N, bool). (Loops, not array expressions, throughout the kernels: each
    array expression is a loop numba compiles separately, which cost seconds of first-run compile.)"""
    r = row_residuals(a, b, x)
    out = np.empty(len(r), dtype=np.bool_)
    for i in range(len(r)):
        out[i] = abs(r[i]) < gate[i]
    return out


@kernel
def _count(mask: np.ndarray) -> int:
    n = 0
    for i in range(len(mask)):
        if mask[i]:
            n += 1
    return n


def _settings(cfg: DopplerConfig, p: int) -> np.ndarray:
    """The config's numbers :func:`_fit_kernel` reads, for ``p`` unknowns (one array: fewer arguments
    to dispatch)."""
    return np.array([cfg.prediction_tolerance, cfg.refine_iterations, max(cfg.min_points, p + 1),
                     cfg.prediction_min_fraction, cfg.min_inlier_fraction, cfg.min_spread], dtype=np.float64)


@kernel
def _fit_kernel(a, b, gates, x0, mode, settings):
    """Everything of :func:`robust_linear_fit` but the RANSAC draws, on full rows (invalid ones kept).

    ``gates`` (3, N): inlier, moving and noise-floor thresholds; ``settings``: :func:`_settings`.
    ``mode`` ``_SCREEN``: validity and spread only (then ``_RANSAC``); ``_SEED``: from the prediction
    ``x0`` and its widened gate (``_RANSAC`` when it does not explain the rows; ``_SCREEN`` when ``x0``
    is not finite); ``_HYPOTHESIS``: from the best RANSAC hypothesis ``x0``. Returns (outcome, count,
    value, solution, covariance, valid, residuals, inliers, moving); count and value are what a
    refusal's reason quotes (valid rows and spread, or inliers and the inliers needed / their spread)."""
    thr, moving_thr, noise_floor = gates[0], gates[1], gates[2]
    tolerance, iterations, need = settings[0], int(settings[1]), int(settings[2])
    min_fraction, min_inlier_fraction, min_spread = settings[3], settings[4], settings[5]
    n, p = a.shape
    for j in range(p):
        if not math.isfinite(x0[j]):
            mode = _SCREEN if mode == _SEED else mode
    valid = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        ok = math.isfinite(b[i])
        for j in range(p):
            ok = ok and math.isfinite(a[i, j])
        valid[i] = ok
    residuals = np.empty(n)
    residuals[:] = np.nan
    inliers = np.zeros(n, dtype=np.bool_)
    moving = np.zeros(n, dtype=np.bool_)
    sol, cov = x0.copy(), np.zeros((p, p))
    m = _count(valid)
    if m < need:
        return _FEW_POINTS, m, 0.0, sol, cov, valid, residuals, inliers, moving
    idx = np.empty(m, dtype=np.int64)                  # the valid rows, compacted
    av, bv, tv = np.empty((m, p)), np.empty(m), np.empty(m)
    m = 0
    for i in range(n):
        if valid[i]:
            idx[m], bv[m], tv[m] = i, b[i], thr[i]
            for j in range(p):
                av[m, j] = a[i, j]
            m += 1
    spread_all = spread(gram_rows(av, bv, np.ones(m, dtype=np.bool_))[0], m)
    if spread_all < min_spread or mode == _SCREEN:
        return _DEGENERATE if spread_all < min_spread else _RANSAC, m, spread_all, sol, cov, valid, residuals, inliers, moving
    if mode == _SEED:
        gate = np.empty(m)
        for i in range(m):
            s = 0.0
            for j in range(p):
                s += abs(av[i, j]) * abs(x0[j])
            gate[i] = tv[i] + tolerance * s
        sol, inl = _refine(av, bv, tv, x0, _classify(av, bv, x0, gate), iterations)
        accept = _count(inl) >= max(need, min_fraction * m)
        drift = sol.copy()
        for j in range(p):
            drift[j] -= x0[j]
        still = _classify(av, np.zeros(m), drift, gate)                  # |a (sol - x0)| < gate
        for i in range(m):
            if inl[i] and not still[i]:
                accept = False
        if not accept:         # the wheels do not explain the rows (slip, stale): RANSAC
            return _RANSAC, m, spread_all, x0.copy(), cov, valid, residuals, inliers, moving
    else:
        sol, inl = _refine(av, bv, tv, x0, _classify(av, bv, x0, tv), iterations)
    n_in = _count(inl)
    need_in = max(need, int(math.ceil(min_inlier_fraction * m)))
    if n_in < need_in:
        return _FEW_INLIERS, n_in, float(need_in), sol, cov, valid, residuals, inliers, moving
    gram_in = gram_rows(av, bv, inl)[0]
    spread_in = spread(gram_in, n_in)
    if spread_in < min_spread:
        return _DEGENERATE_INLIERS, n_in, spread_in, sol, cov, valid, residuals, inliers, moving
    res = row_residuals(av, bv, sol)
    ss, floor2 = 0.0, 0.0
    for i in range(m):
        if inl[i]:
            ss += res[i] * res[i]
            floor2 += noise_floor[idx[i]] ** 2
    sigma2 = max(ss / max(n_in - p, 1), floor2 / n_in)
    cov = inverse(gram_in)
    for j in range(p):
        for k in range(p):
            cov[j, k] *= sigma2
    for i in range(m):
        k = idx[i]
        residuals[k], inliers[k] = res[i], inl[i]
        moving[k] = abs(res[i]) > moving_thr[k]
    return _OK, n_in, spread_in, sol, cov, valid, residuals, inliers, moving


def _smallest(keys: np.ndarray, p: int) -> np.ndarray:
    """Column indices (k, p) of the p smallest keys of each row, smallest first: the first p columns
    of ``argsort(keys, axis=1)`` (random sets without replacement) in p passes instead of a sort."""
    keys = keys.copy()
    rows = np.arange(len(keys))
    out = np.empty((len(keys), p), dtype=np.intp)
    for j in range(p):
        out[:, j] = np.argmin(keys, axis=1)
        keys[rows, out[:, j]] = np.inf
    return out


def _minimal_solves(am: np.ndarray, bm: np.ndarray) -> np.ndarray:
    """Solutions (k', p) of the non-singular minimal systems ``am`` (k, p, p) x = ``bm`` (k, p);
    2 x 2 systems by Cramer's rule (the planar and non-holonomic models), larger ones by LU."""
    if am.shape[1] == 2:
        det = am[:, 0, 0] * am[:, 1, 1] - am[:, 0, 1] * am[:, 1, 0]
        good = np.abs(det) > _SINGULAR
        a, b, d = am[good], bm[good], det[good]
        return np.column_stack([(b[:, 0] * a[:, 1, 1] - a[:, 0, 1] * b[:, 1]) / d,
                                (a[:, 0, 0] * b[:, 1] - b[:, 0] * a[:, 1, 0]) / d])
    good = np.abs(np.linalg.det(am)) > _SINGULAR
    return np.linalg.solve(am[good], bm[good][..., None])[..., 0]


def robust_linear_fit(a: np.ndarray, b: np.ndarray, threshold: np.ndarray, moving_threshold: np.ndarray,
                      noise_floor: np.ndarray, cfg: DopplerConfig, rng: np.random.Generator,
                      prediction: np.ndarray | None = None) -> DopplerFit:
    """RANSAC (MSAC score) + least squares for ``a @ x = b`` with per-row gates.

    ``a`` (N, p), ``b`` (N,) m/s; ``threshold``, ``moving_threshold`` and ``noise_floor`` (N,) m/s
    are the inlier gate, the moving gate and the floor of the residual sigma. Rows with non-finite
    values are invalid (kept in the output, never inliers). Minimal sets have p rows; all
    ``cfg.ransac_hypotheses`` sets are solved at once (batched).

    ``prediction`` (p,) is an a-priori ``x`` (the wheel odometry's). Its inliers, gated at ``threshold``
    widened by ``cfg.prediction_tolerance`` of each row's predicted magnitude, seed the same least-squares
    refinement in place of the RANSAC hypothesis (no random draws). RANSAC runs instead when fewer than
    ``cfg.prediction_min_fraction`` of the valid rows end up inliers, or when the refined solution leaves
    that gate on one of its inliers (it drifted away from the prediction: the wheels slip or stall).
    ``DopplerFit.predicted`` says which.
    """
    a = np.ascontiguousarray(a, dtype=np.float64)
    gates = np.stack([np.asarray(v, dtype=np.float64).reshape(len(a)) for v in (threshold, moving_threshold, noise_floor)])
    return _robust_fit(a, b, gates, cfg, _settings(cfg, a.shape[1]), rng, prediction)


def _robust_fit(a: np.ndarray, b: np.ndarray, gates: np.ndarray, cfg: DopplerConfig, settings: np.ndarray,
                rng: np.random.Generator, prediction: np.ndarray | None) -> DopplerFit:
    """:func:`robust_linear_fit` with the gates stacked (3, N) and ``settings`` (:func:`_settings`) given:
    ``a`` (N, p) and ``gates`` C-contiguous float64."""
    n, p = a.shape
    b = np.ascontiguousarray(b, dtype=np.float64)
    if b.shape != (n,) or gates.shape != (3, n):
        raise ValueError(f"a is {a.shape}: b must be ({n},) and the gates (3, {n}), got {b.shape} and {gates.shape}")
    x0 = np.zeros(p) if prediction is None else np.array(prediction, dtype=np.float64).reshape(p)
    out = _fit_kernel(a, b, gates, x0, _SCREEN if prediction is None else _SEED, settings)
    predicted = out[0] != _RANSAC
    if out[0] == _RANSAC:
        valid = out[5]
        idx = np.flatnonzero(valid)
        av, bv, thr = a[idx], b[idx], gates[0][idx]
        sets = _smallest(rng.random((cfg.ransac_hypotheses, len(idx))), p)   # (k, p) distinct rows
        x = _minimal_solves(av[sets], bv[sets])                               # (k', p)
        if len(x) == 0:
            return _refuse(n, valid, "degenerate geometry: every minimal set is singular")
        res = bv[None, :] - x @ av.T
        cost = np.minimum(res ** 2, thr[None, :] ** 2).sum(axis=1)            # MSAC
        out = _fit_kernel(a, b, gates, np.ascontiguousarray(x[int(np.argmin(cost))]), _HYPOTHESIS, settings)
    code, count, value, sol, cov, valid, residuals, inliers, moving = out
    if code == _OK:
        return DopplerFit(sol, cov, valid, residuals, inliers, moving, predicted=predicted)
    m, need = int(valid.sum()), int(settings[2])
    reason = {_FEW_POINTS: f"too few points: {count} valid, need {need}",
              _DEGENERATE: f"degenerate geometry: spread {value:.3f} < {cfg.min_spread}",
              _FEW_INLIERS: f"too few inliers: {count} of {m}, need {int(value)}",
              _DEGENERATE_INLIERS: f"degenerate inlier geometry: spread {value:.3f} < {cfg.min_spread}"}[int(code)]
    return DopplerFit(None, None, valid, residuals, inliers, moving, reason)
