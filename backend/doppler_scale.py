"""Doppler forward speed as a wheel-scale observation, with the elevation-window bias modelled.

A static point's radial velocity is ``v_r = -(d . v_sensor)``, ``d`` its true unit direction, whose
horizontal part is ``cos(el) (cos az, sin az)``. The ego-motion solve (``frontend.doppler.ego_motion``)
uses the *measured* elevation ``e_m = el + n``, ``n ~ N(0, sigma^2)``. A TI radar keeps a detection only
when its measured angles lie in the chirp file's ``aoaFovCfg`` window ``[e0, e1]``, and the returns pile
up at the window's edges (on the thesis corridor ~58 % at the lower edge -15 deg, where the beam meets
the walls low, ~28 % at 0 deg), so ``e_m`` of an edge return is biased inwards, ``cos(e_m)`` is too
large at the lower edge and the solved speed comes out ~0.45 % low (docs/backend.md "Doppler elevation
bias"). A uniform prior on ``el`` would push the wrong way: the prior has to be the data's.

Model (empirical Bayes, per radar): ``el`` takes values on a grid over ``[e0, e1]`` with unknown weights;
the measured elevations are that mixture of normals, truncated to the window. The weights are the
nonparametric maximum-likelihood estimate from a histogram of every inlier's ``e_m`` so far (EM, warm-started,
one iteration per scan). Each point's horizontal direction is then scaled by
``E[cos el | e_m] / cos(e_m)`` and (v, w) re-solved by least squares over the Doppler fit's inliers.
Angles in rad in each radar's mounting frame (elevation above its x-y plane); directions and lever
arms in ``base_link``.

One radar with a short lever arm (turtlebot3_1radar: 0.07 m) cannot observe the yaw rate: the ``w`` column
of the design is ``lever x dy`` (< 0.07), so the joint (v, w) solve is refused for its angular spread on
every scan. :func:`speed_given_yaw_rate` then solves ``v`` alone with ``w`` held at the wheels' yaw rate
(its error enters ``v`` only through that lever arm, and is carried into the variance).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from scipy.special import ndtr

from mmwave_slam.configs.robot import Robot
from mmwave_slam.frontend.config import DopplerConfig
from mmwave_slam.frontend.doppler import (DopplerFit, _design_row, doppler_gates, ego_design, robust_linear_fit,
                                          scan_directions)
from mmwave_slam.frontend.small_linalg import solve_rows
from mmwave_slam.frontend.scan import MergedScan
from mmwave_slam.jit import kernel

# Numerical resolution of the deconvolution (not tunables): the grid (10 mrad) and histogram (5 mrad)
# are far finer than the ~50 mrad elevation noise; one warm-started EM iteration per merged scan
# recovers edge masses to 0.03 within 400 scans (tests/test_doppler_scale.py), ~10 us per scan compiled.
_NODES = 27
_BINS = 52
_WEIGHT_FLOOR = 1e-300   # weights stay normal floats (subnormal arithmetic is ~20x slower; runs of hours)


@kernel
def _add_and_em(e_m, radar, lo, width, active, counts, weights, bin_lik, lik_by_node, cos, centre_cos):
    """:meth:`ElevationPrior.add_and_ratio` on the prior's arrays: ``counts`` (R, B) updated in place;
    returns (ratios (N,), new weights (R, K), new table (R, B), False), True last for a radar index
    out of range. The EM step does not form the (R, B, K) responsibilities; the table uses the
    weights before the step (one iteration behind); radars with no counts keep their weights; a weight
    never falls below ``_WEIGHT_FLOOR``. ``lik_by_node`` (R, K, B) is ``bin_lik`` (R, B, K) transposed:
    each inner loop runs over contiguous memory."""
    n_r, n_b, n_k = bin_lik.shape
    n = len(e_m)
    ratio, idx = np.ones(n), np.full(n, -1)
    for i in range(n):
        if radar[i] < 0 or radar[i] >= n_r:
            return ratio, weights, centre_cos, True            # nothing counted
    for i in range(n):
        r = radar[i]
        pos = (e_m[i] - lo[r]) / width[r]
        if pos >= 0.0 and pos <= n_b and active[r]:            # False for NaN too
            idx[i] = min(int(pos), n_b - 1)
            counts[r, idx[i]] += 1.0
    # each sum runs over its index in order; the loops are nested so that the sums of one pass are
    # independent of each other (no chain of dependent additions: ~5x faster, same values)
    table, new_w = np.empty((n_r, n_b)), np.empty((n_r, n_k))
    s, t, acc = np.empty(n_b), np.empty(n_b), np.empty(n_k)
    for r in range(n_r):
        s[:] = 0.0
        t[:] = 0.0
        acc[:] = 0.0
        for k in range(n_k):
            w, wc = weights[r, k], weights[r, k] * cos[r, k]
            for b in range(n_b):
                s[b] += lik_by_node[r, k, b] * w
                t[b] += lik_by_node[r, k, b] * wc
        total = 0.0
        for b in range(n_b):
            s[b] = max(s[b], 1e-300)                          # the denominator
            table[r, b] = t[b] / s[b] / centre_cos[r, b]
            total += counts[r, b]
            c = counts[r, b] / s[b]
            for k in range(n_k):
                acc[k] += c * bin_lik[r, b, k]
        for k in range(n_k):
            new_w[r, k] = max(weights[r, k] * acc[k] / max(total, 1.0), _WEIGHT_FLOOR) if total > 0 else weights[r, k]
    for i in range(n):
        if idx[i] >= 0:
            ratio[i] = table[radar[i], idx[i]]
    return ratio, new_w, table, False


@kernel
def _elevations(dirs, inliers, radar, rot_z):
    """Indices (M,) of the inliers with a finite direction and their measured elevations (M,) rad:
    ``arcsin((R^T d)_z)``, ``rot_z`` (R, 3) the third column of each radar's rotation; True last when
    a radar index is out of range."""
    n = len(inliers)
    use, e_m = np.empty(n, dtype=np.int64), np.empty(n)
    m = 0
    for i in range(n):
        d0, d1, d2 = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        if inliers[i] and math.isfinite(d0) and math.isfinite(d1) and math.isfinite(d2):
            k = radar[i]
            if k < 0 or k >= rot_z.shape[0]:
                return use[:0], e_m[:0], True
            z = rot_z[k, 0] * d0 + rot_z[k, 1] * d1 + rot_z[k, 2] * d2
            e_m[m], use[m] = math.asin(min(max(z, -1.0), 1.0)), i
            m += 1
    return use[:m], e_m[:m], False


@kernel
def _corrected_solve(dirs, use, ratio, radar, levers, doppler, lateral, yaw_rate, has_yaw):
    """Least-squares (v, w[, v_y]) over the rows ``use`` with their horizontal directions scaled by
    ``ratio``; with ``has_yaw`` only ``(v,)``, w held at ``yaw_rate``."""
    m = len(use)
    a, b = np.empty((m, 3 if lateral else 2)), np.empty(m)
    for j in range(m):
        i, k = use[j], radar[use[j]]
        _design_row(a, j, dirs[i, 0] * ratio[j], dirs[i, 1] * ratio[j], levers[k, 0], levers[k, 1])
        b[j] = doppler[i]
    if has_yaw:
        a1 = np.empty((m, 1))
        for j in range(m):
            b[j] = b[j] - a[j, 1] * yaw_rate
            a1[j, 0] = a[j, 0]
        return solve_rows(a1, b, np.ones(m, dtype=np.bool_))
    return solve_rows(a, b, np.ones(m, dtype=np.bool_))


class ElevationPrior:
    """Distributions of the true elevation of the returns of R radars, each over its own window (rad),
    estimated from the measured elevations (see the module docstring). Radar ``k`` with an empty window
    (``e1 <= e0``: a 2-D array measures no elevation) is left uncorrected."""

    def __init__(self, windows, sigma: float):
        win = np.asarray(windows, dtype=np.float64).reshape(-1, 2)
        if sigma <= 0:
            raise ValueError(f"elevation sigma must be > 0 rad, got {sigma}")
        self.sigma = float(sigma)
        self.active = win[:, 1] > win[:, 0]
        lo, hi = win[:, 0], np.where(self.active, win[:, 1], win[:, 0] + 1.0)   # placeholder span if inactive
        frac = np.linspace(0.0, 1.0, _NODES)
        self.nodes = lo[:, None] + (hi - lo)[:, None] * frac                      # (R, K)
        self._lo, self._width = np.ascontiguousarray(lo), (hi - lo) / _BINS
        centres = lo[:, None] + self._width[:, None] * (np.arange(_BINS) + 0.5)   # (R, B)
        self._z = ndtr((hi[:, None] - self.nodes) / sigma) - ndtr((lo[:, None] - self.nodes) / sigma)
        self._bin_lik = np.exp(-0.5 * np.square((centres[:, :, None] - self.nodes[:, None, :]) / sigma)) / self._z[:, None, :]
        self._lik_by_node = np.ascontiguousarray(self._bin_lik.transpose(0, 2, 1))
        self._cos = np.cos(self.nodes)
        self._centre_cos = np.ascontiguousarray(np.cos(centres))
        self.counts = np.zeros((len(win), _BINS))
        self.weights = np.full((len(win), _NODES), 1.0 / _NODES)   # mixing weights of the *observed* mixture
        self._table = np.ones((len(win), _BINS))                     # E[cos el | bin] / cos(bin centre)

    def add_and_ratio(self, e_m: np.ndarray, radar: np.ndarray) -> np.ndarray:
        """Add measured elevations ``e_m`` (N,) rad of radars ``radar`` (N, int) to the histograms,
        refine the weights by EM, and return ``E[cos el | e_m] / cos(e_m)`` (N,) per point (the
        bin-centre value: 5 mrad bins on the thesis window, so the rounding averages out); points
        outside their window or of a radar without one get 1 and are not counted."""
        ratio, weights, table, bad = _add_and_em(
            np.ascontiguousarray(e_m, dtype=np.float64), np.ascontiguousarray(radar, dtype=np.int64), self._lo,
            self._width, self.active, self.counts, self.weights, self._bin_lik, self._lik_by_node, self._cos,
            self._centre_cos)
        if bad:
            raise IndexError(f"radar index out of range for {len(self.counts)} radars: {np.unique(radar)}")
        self.weights, self._table = weights, table
        return ratio

    def add(self, e_m, radar) -> None:
        """:meth:`add_and_ratio` without the ratios."""
        self.add_and_ratio(np.asarray(e_m, dtype=np.float64), np.asarray(radar, dtype=np.int64))

    def expected_cos(self, e_m: np.ndarray, radar: np.ndarray) -> np.ndarray:
        """``E[cos el | e_m]`` (N,), exact for each point (not binned)."""
        e_m, radar = np.asarray(e_m, dtype=np.float64), np.asarray(radar, dtype=np.int64)
        post = (np.exp(-0.5 * np.square((e_m[:, None] - self.nodes[radar]) / self.sigma))
                / self._z[radar] * self.weights[radar])
        return np.einsum("nk,nk->n", post, self._cos[radar]) / np.maximum(post.sum(axis=1), 1e-300)

    def true_distribution(self, radar: int = 0) -> np.ndarray:
        """Weights of the true elevations on ``nodes[radar]`` (sum 1): the observed ones over P(kept)."""
        p = self.weights[radar] / self._z[radar]
        return p / p.sum()


class DopplerSpeed:
    """Elevation-corrected (v, w) of ``base_link`` from merged scans of one robot; ``scan.radar``
    indexes ``robot.radars``. ``sigma``: the radars' elevation noise (rad)."""

    def __init__(self, robot: Robot, sigma: float):
        ext = [robot.extrinsic(r.name) for r in robot.radars]
        self.rotations = np.array([e[:3, :3] for e in ext]).reshape(-1, 3, 3)
        self.levers = np.array([e[:3, 3] for e in ext]).reshape(-1, 3)
        self._rot_z = np.ascontiguousarray(self.rotations[:, :, 2])     # (R^T d)_z = d . (third column)
        self.prior = ElevationPrior([robot.radar_model(r.name).elevation_fov_rad for r in robot.radars], sigma)

    def speed(self, scan: MergedScan, fit: DopplerFit, yaw_rate: float | None = None,
              directions: np.ndarray | None = None) -> np.ndarray | None:
        """(v m/s, w rad/s) re-solved over ``fit.inliers`` with the corrected directions; None when the
        fit was refused or fewer than 3 inliers have a direction. With ``yaw_rate`` (rad/s; ``fit`` from
        :func:`speed_given_yaw_rate`) only ``v`` is re-solved and ``w`` is returned as given.
        ``directions``: ``frontend.doppler.scan_directions(scan)`` when the caller has them."""
        if not fit.ok:
            return None
        dirs = np.ascontiguousarray(scan_directions(scan) if directions is None else directions, dtype=np.float64)
        radar = np.ascontiguousarray(scan.radar, dtype=np.int64)
        if not (len(dirs) == len(radar) == len(fit.inliers)) or dirs.shape[1:] != (3,):
            raise ValueError(f"scan has {len(radar)} points, fit {len(fit.inliers)}, directions {dirs.shape}")
        use, e_m, bad = _elevations(dirs, fit.inliers, radar, self._rot_z)
        if bad:
            raise IndexError(f"scan.radar indexes {len(self._rot_z)} radars, got {np.unique(radar)}")
        if len(use) < 3:
            return None
        ratio = self.prior.add_and_ratio(e_m, radar[use])
        sol = _corrected_solve(dirs, use, ratio, radar, self.levers, np.ascontiguousarray(scan.doppler, dtype=np.float64),
                               len(fit.params) > 2, 0.0 if yaw_rate is None else float(yaw_rate), yaw_rate is not None)
        # (the fit checked the spread of these inliers)
        if yaw_rate is not None:
            sol = np.array([sol[0], yaw_rate])
        return sol[:2] if np.isfinite(sol).all() else None


def speed_given_yaw_rate(scan: MergedScan, levers: np.ndarray, resolutions: np.ndarray, yaw_rate: float,
                         yaw_rate_var: float, cfg: DopplerConfig, rng: np.random.Generator,
                         prediction: np.ndarray | None = None, directions: np.ndarray | None = None) -> DopplerFit:
    """Forward speed ``v`` (m/s) of ``base_link`` alone, by the same RANSAC + least squares as the joint
    solve, with the yaw rate held at ``yaw_rate`` (rad/s, variance ``yaw_rate_var``; the wheels'):
    ``v_r + a_w w = a_v v``. ``levers`` (R, 3) m and ``resolutions`` (R,) m/s per radar. The fit's
    ``params`` is ``(v,)``, its 1 x 1 covariance includes ``yaw_rate_var`` through the lever arm.
    ``prediction`` (1,): an a-priori ``v`` (the wheels') seeding the solve (``robust_linear_fit``);
    ``directions``: ``frontend.doppler.scan_directions(scan)`` when the caller has them."""
    dirs = scan_directions(scan) if directions is None else directions.copy()
    dirs[scan.synthetic] = np.nan
    a = ego_design(dirs, np.asarray(levers, dtype=np.float64).reshape(-1, 3)[scan.radar], lateral=False)
    b = scan.doppler - a[:, 1] * yaw_rate
    fit = robust_linear_fit(a[:, :1], b, *doppler_gates(np.asarray(resolutions)[scan.radar], len(b), cfg), cfg, rng,
                            prediction)
    if not fit.ok:
        return fit
    a_in = a[fit.inliers]
    gain = float(a_in[:, 0] @ a_in[:, 1] / (a_in[:, 0] @ a_in[:, 0]))   # dv / dw of the least squares
    return replace(fit, covariance=fit.covariance + gain ** 2 * yaw_rate_var)
