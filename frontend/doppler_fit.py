"""Robust linear fit with per-row gates: the solver behind the Doppler ego-velocity (frontend/doppler.py).

``a @ x = b`` (``a`` N x p, p = 1, 2 or 3: speed-only, non-holonomic, lateral or 3-D models) is solved
by least squares on a consensus set seeded either by an a-priori ``x`` (the wheel odometry's) or by
RANSAC over minimal sets (MSAC score); then re-gated, and the covariance and per-row residuals, inlier
and moving flags are formed. Everything after the random draws runs in one compiled kernel
(:func:`_fit_kernel`, ``mmwave_slam.jit``): a merged frame has tens of rows, where numpy's per-call
overhead, not arithmetic, set the cost. The RANSAC hypotheses stay batched numpy (1 solve in ~2000 on
the corridor) and draw the same random numbers as before. All randomness comes from the generator
passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mmwave_slam.frontend.config import DopplerConfig
from mmwave_slam.jit import kernel

_SINGULAR = 1e-9       # |det| of a minimal set below this: no unique solution (numerical guard)
_PINV_RCOND = 1e-13    # eigenvalue of a Gram matrix below this share of the largest: zero (rounding level)
_JACOBI_TINY = 1e-18   # off-diagonal below this share of its diagonal geometric mean: zero (Jacobi converged)
_JACOBI_SWEEPS = 30    # bound on the Jacobi sweeps (p <= 3 converges in ~4)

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
def _sym_eig(gram: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (p,) and eigenvectors (columns of a p x p matrix) of a small symmetric matrix by
    cyclic Jacobi rotations (accurate to rounding for p <= 3; no LAPACK in the compiled kernels: they
    compile and load several times faster)."""
    p = gram.shape[0]
    a, v = gram.copy(), np.eye(p)
    for _ in range(_JACOBI_SWEEPS):
        rotated = False
        for i in range(p - 1):
            for j in range(i + 1, p):
                if abs(a[i, j]) <= _JACOBI_TINY * math.sqrt(abs(a[i, i] * a[j, j])):
                    a[i, j] = a[j, i] = 0.0
                    continue
                rotated = True
                theta = (a[j, j] - a[i, i]) / (2.0 * a[i, j])
                t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0)) if abs(theta) < 1e150 else 0.5 / abs(theta)
                t = t if theta >= 0.0 else -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                sn = t * c
                for k in range(p):                  # columns i, j of a and v: a J, v J
                    aki, akj = a[k, i], a[k, j]
                    a[k, i], a[k, j] = c * aki - sn * akj, sn * aki + c * akj
                    vki, vkj = v[k, i], v[k, j]
                    v[k, i], v[k, j] = c * vki - sn * vkj, sn * vki + c * vkj
                for k in range(p):                  # rows i, j: J^T (a J)
                    aik, ajk = a[i, k], a[j, k]
                    a[i, k], a[j, k] = c * aik - sn * ajk, sn * aik + c * ajk
                a[i, j] = a[j, i] = 0.0
        if not rotated:
            break
    w = np.empty(p)
    for i in range(p):
        w[i] = a[i, i]
    return w, v


@kernel
def _spread(gram: np.ndarray, rows: int) -> float:
    """Smallest singular value of a design matrix over sqrt(rows): ~ the angular spread (rad), from
    its p x p Gram matrix ``gram`` (the same value as the SVD of the tall matrix, far cheaper; 2 x 2
    in closed form, the planar and non-holonomic models)."""
    if gram.shape[0] == 2 and gram.shape[1] == 2:
        a, b, c = float(gram[0, 0]), float(gram[0, 1]), float(gram[1, 1])
        low = 0.5 * (a + c) - math.hypot(0.5 * (a - c), b)
    else:
        low = float(np.min(_sym_eig(gram)[0]))
    return math.sqrt(max(low, 0.0) / rows)


@kernel
def _gram(a: np.ndarray, b: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``a^T a`` (p, p) and ``a^T b`` (p,) over the rows where ``rows`` (N, bool) is True."""
    p = a.shape[1]
    gram, rhs = np.zeros((p, p)), np.zeros(p)
    for i in range(a.shape[0]):
        if rows[i]:
            for j in range(p):
                rhs[j] += a[i, j] * b[i]
                for k in range(p):
                    gram[j, k] += a[i, j] * a[i, k]
    return gram, rhs


@kernel
def _pinv_apply(gram: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``pinv(gram) @ rhs`` for a symmetric positive semi-definite ``gram``: eigenvalues at the rounding
    level of the largest (``_PINV_RCOND``) count as zero. With ``gram = A^T A``, ``rhs = A^T b`` it is
    the minimum-norm least-squares solution of ``A x = b`` (numpy.linalg.lstsq's)."""
    w, v = _sym_eig(gram)
    cut = _PINV_RCOND * np.max(np.abs(w)) if len(w) else 0.0
    out = np.zeros(len(rhs))
    for i in range(len(w)):
        if w[i] > cut:
            proj = 0.0
            for k in range(len(rhs)):
                proj += v[k, i] * rhs[k]
            for k in range(len(rhs)):
                out[k] += v[k, i] * (proj / w[i])
    return out


@kernel
def _solve_rows(a: np.ndarray, b: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """:func:`normal_solve` over the rows where ``rows`` is True."""
    gram, rhs = _gram(a, b, rows)
    p = len(rhs)
    if p == 1 and gram[0, 0] > 0:
        return rhs / gram[0, 0]
    if p == 2:
        det = gram[0, 0] * gram[1, 1] - gram[0, 1] * gram[1, 0]
        if abs(det) > _SINGULAR * (gram[0, 0] * gram[1, 1]):
            out = np.empty(2)
            out[0] = (gram[1, 1] * rhs[0] - gram[0, 1] * rhs[1]) / det
            out[1] = (gram[0, 0] * rhs[1] - gram[1, 0] * rhs[0]) / det
            return out
    return _pinv_apply(gram, rhs)


def normal_solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least squares ``a @ x = b`` by the normal equations (``a`` full rank: its spread was checked
    or its rows are a consensus set), 1 x 1 and 2 x 2 in closed form, else (3 unknowns, or singular)
    by the eigen-decomposition of ``a^T a``: the minimum-norm solution, lstsq's, when singular."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    return _solve_rows(a, np.ascontiguousarray(b, dtype=np.float64), np.ones(len(a), dtype=np.bool_))


@kernel
def _inverse(gram: np.ndarray) -> np.ndarray:
    """Inverse of a non-singular Gram matrix (its spread was checked), 1 x 1 and 2 x 2 in closed form,
    larger ones from the eigen-decomposition."""
    p = gram.shape[0]
    if p == 1:
        return 1.0 / gram
    if p == 2:
        det = gram[0, 0] * gram[1, 1] - gram[0, 1] * gram[1, 0]
        out = np.empty((2, 2))
        out[0, 0], out[0, 1] = gram[1, 1] / det, -gram[0, 1] / det
        out[1, 0], out[1, 1] = -gram[1, 0] / det, gram[0, 0] / det
        return out
    w, v = _sym_eig(gram)
    out = np.zeros((p, p))
    for i in range(p):
        for j in range(p):
            for k in range(p):
                out[i, j] += v[i, k] * (v[j, k] / w[k])
    return out


@kernel
def _residuals(a: np.ndarray, b: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``b - a @ x`` (N,)."""
    out = np.empty(a.shape[0])
    for i in range(a.shape[0]):
        s = 0.0
        for j in range(a.shape[1]):
            s += a[i, j] * x[j]
        out[i] = b[i] - s
    return out


@kernel
def _refine(av: np.ndarray, bv: np.ndarray, thr: np.ndarray, sol: np.ndarray, inl: np.ndarray,
            iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """``iterations`` rounds of least squares on the inliers ``inl`` and re-classification at ``thr``
    from the starting solution ``sol``; returns the solution and its inlier mask."""
    for _ in range(iterations):
        if _count(inl) < len(sol):
            break
        sol = _solve_rows(av, bv, inl)
        inl = _classify(av, bv, sol, thr)
    return sol, inl


@kernel
def _classify(a: np.ndarray, b: np.ndarray, x: np.ndarray, gate: np.ndarray) -> np.ndarray:
    """``|b - a @ x| < gate`` (N, bool). (Loops, not array expressions, throughout the kernels: each
    array expression is a loop numba compiles separately, which cost seconds of first-run compile.)"""
    r = _residuals(a, b, x)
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
    spread = _spread(_gram(av, bv, np.ones(m, dtype=np.bool_))[0], m)
    if spread < min_spread or mode == _SCREEN:
        return _DEGENERATE if spread < min_spread else _RANSAC, m, spread, sol, cov, valid, residuals, inliers, moving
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
            return _RANSAC, m, spread, x0.copy(), cov, valid, residuals, inliers, moving
    else:
        sol, inl = _refine(av, bv, tv, x0, _classify(av, bv, x0, tv), iterations)
    n_in = _count(inl)
    need_in = max(need, int(math.ceil(min_inlier_fraction * m)))
    if n_in < need_in:
        return _FEW_INLIERS, n_in, float(need_in), sol, cov, valid, residuals, inliers, moving
    gram_in = _gram(av, bv, inl)[0]
    spread_in = _spread(gram_in, n_in)
    if spread_in < min_spread:
        return _DEGENERATE_INLIERS, n_in, spread_in, sol, cov, valid, residuals, inliers, moving
    res = _residuals(av, bv, sol)
    ss, floor2 = 0.0, 0.0
    for i in range(m):
        if inl[i]:
            ss += res[i] * res[i]
            floor2 += noise_floor[idx[i]] ** 2
    sigma2 = max(ss / max(n_in - p, 1), floor2 / n_in)
    cov = _inverse(gram_in)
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
