"""Doppler ego-velocity from radar points, and the moving points that contradict it.

A static point seen in direction ``d`` (unit vector radar -> point) has the radial velocity
``v_r = -(d . v_sensor)`` (TI SDK sign: positive = moving away; ``io/events.py``, ``sim/radar.py``).

* One radar: :func:`sensor_velocity` solves ``v_sensor`` in the radar's own frame, 3-D or planar
  (``v_z = 0``), by RANSAC over minimal sets (3 or 2 points) and least squares on the inliers.
* Several radars (Kellner et al. 2014, "Instantaneous ego-motion estimation using multiple Doppler
  radars"): a radar at lever arm ``l`` in ``base_link`` moves at ``(v - w l_y, v_y + w l_x, 0)``, so
  every point's ``v_r`` is linear in the base motion ``(v, w[, v_y])``. :func:`ego_motion` solves it
  over all radars jointly; :func:`ego_motion_from_frames` and :func:`ego_motion_from_scan` build the
  rows from :class:`RadarFrame` lists or a :class:`MergedScan`.
* Points whose residual exceeds ``moving_threshold_bins`` velocity bins are moving objects
  (:func:`flag_moving` sets ``MergedScan.moving``; :attr:`DopplerFit.moving` for frames).

A solve is refused (``params is None`` and a ``reason``) with too few valid points, a degenerate
angular spread, or too small a consensus. All randomness comes from the generator passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from mmwave_slam.configs.robot import Robot
from mmwave_slam.frontend.config import DopplerConfig
from mmwave_slam.frontend.scan import MergedScan
from mmwave_slam.io.events import DOPPLER, RadarFrame

_MIN_RANGE = 1e-6      # m: a point closer than this has no direction (numerical guard, not a tunable)
_SINGULAR = 1e-9       # |det| of a minimal set below this: no unique solution (numerical guard)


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


def _spread(gram: np.ndarray, rows: int) -> float:
    """Smallest singular value of a design matrix over sqrt(rows): ~ the angular spread (rad), from
    its p x p Gram matrix ``gram`` (the same value as the SVD of the tall matrix, far cheaper; 2 x 2
    in closed form, the planar and non-holonomic models)."""
    if gram.shape == (2, 2):
        a, b, c = float(gram[0, 0]), float(gram[0, 1]), float(gram[1, 1])
        low = 0.5 * (a + c) - math.hypot(0.5 * (a - c), b)
    else:
        low = float(np.linalg.eigvalsh(gram)[0])
    return math.sqrt(max(low, 0.0) / rows)


def normal_solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least squares ``a @ x = b`` by the normal equations (``a`` full rank: its spread was checked
    or its rows are a consensus set), 1 x 1 and 2 x 2 in closed form; lstsq when they are singular."""
    gram, rhs = a.T @ a, a.T @ b
    if gram.shape == (1, 1) and gram[0, 0] > 0:
        return rhs / gram[0, 0]
    if gram.shape == (2, 2):
        det = gram[0, 0] * gram[1, 1] - gram[0, 1] * gram[1, 0]
        if abs(det) > _SINGULAR * (gram[0, 0] * gram[1, 1]):
            return np.array([gram[1, 1] * rhs[0] - gram[0, 1] * rhs[1], gram[0, 0] * rhs[1] - gram[1, 0] * rhs[0]]) / det
    try:
        return np.linalg.solve(gram, rhs)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(a, b, rcond=None)[0]


def _inverse(gram: np.ndarray) -> np.ndarray:
    """Inverse of a non-singular Gram matrix (its spread was checked), 1 x 1 and 2 x 2 in closed form."""
    if gram.shape == (1, 1):
        return 1.0 / gram
    if gram.shape == (2, 2):
        det = gram[0, 0] * gram[1, 1] - gram[0, 1] * gram[1, 0]
        return np.array([[gram[1, 1], -gram[0, 1]], [-gram[1, 0], gram[0, 0]]]) / det
    return np.linalg.inv(gram)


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
    n, p = a.shape
    valid = np.isfinite(a).all(axis=1) & np.isfinite(b)
    idx = np.flatnonzero(valid)
    need = max(cfg.min_points, p + 1)
    if len(idx) < need:
        return _refuse(n, valid, f"too few points: {len(idx)} valid, need {need}")
    av, bv, thr = a[idx], b[idx], threshold[idx]
    spread = _spread(av.T @ av, len(av))
    if spread < cfg.min_spread:
        return _refuse(n, valid, f"degenerate geometry: spread {spread:.3f} < {cfg.min_spread}")
    refined = None
    if prediction is not None and np.isfinite(prediction).all():
        x0 = np.asarray(prediction, dtype=np.float64).reshape(p)
        gate = thr + cfg.prediction_tolerance * (np.abs(av) @ np.abs(x0))
        refined = _refine(av, bv, thr, x0, np.abs(bv - av @ x0) < gate, cfg)
        sol, inl = refined
        if (inl.sum() < max(need, cfg.prediction_min_fraction * len(idx))
                or not (np.abs(av[inl] @ (sol - x0)) < gate[inl]).all()):
            refined = None            # the wheels do not explain the scan (slip, stale): RANSAC
    predicted = refined is not None
    if refined is None:
        k = cfg.ransac_hypotheses
        sets = _smallest(rng.random((k, len(idx))), p)                      # (k, p) distinct rows
        am, bm = av[sets], bv[sets]
        x = _minimal_solves(am, bm)                                         # (k', p)
        if len(x) == 0:
            return _refuse(n, valid, "degenerate geometry: every minimal set is singular")
        res = bv[None, :] - x @ av.T
        cost = np.minimum(res ** 2, thr[None, :] ** 2).sum(axis=1)          # MSAC
        best = x[int(np.argmin(cost))]
        refined = _refine(av, bv, thr, best, np.abs(res[int(np.argmin(cost))]) < thr, cfg)
    sol, inl = refined
    n_in = int(inl.sum())
    need_in = max(need, int(np.ceil(cfg.min_inlier_fraction * len(idx))))
    if n_in < need_in:
        return _refuse(n, valid, f"too few inliers: {n_in} of {len(idx)}, need {need_in}")
    a_in = av[inl]
    gram_in = a_in.T @ a_in
    spread_in = _spread(gram_in, n_in)
    if spread_in < cfg.min_spread:
        return _refuse(n, valid, f"degenerate inlier geometry: spread {spread_in:.3f} < {cfg.min_spread}")
    r_in = bv[inl] - a_in @ sol
    dof = max(n_in - p, 1)
    sigma2 = max(float(r_in @ r_in) / dof, float(np.mean(noise_floor[idx][inl] ** 2)))
    cov = sigma2 * _inverse(gram_in)
    residuals = np.full(n, np.nan)
    residuals[idx] = bv - av @ sol
    inliers = np.zeros(n, dtype=bool)
    inliers[idx[inl]] = True
    moving = np.zeros(n, dtype=bool)
    moving[idx] = np.abs(residuals[idx]) > moving_threshold[idx]
    return DopplerFit(sol, cov, valid, residuals, inliers, moving, predicted=predicted)


def _refine(av: np.ndarray, bv: np.ndarray, thr: np.ndarray, sol: np.ndarray, inl: np.ndarray,
            cfg: DopplerConfig) -> tuple[np.ndarray, np.ndarray]:
    """``cfg.refine_iterations`` rounds of least squares on the inliers ``inl`` and re-classification at
    ``thr`` from the starting solution ``sol``; returns the solution and its inlier mask."""
    for _ in range(cfg.refine_iterations):
        if inl.sum() < len(sol):
            break
        sol = normal_solve(av[inl], bv[inl])
        inl = np.abs(bv - av @ sol) < thr
    return sol, inl


def unit_directions(xyz: np.ndarray) -> np.ndarray:
    """Unit vectors (N, 3) towards points ``xyz`` (N, 3) m; NaN rows for points at the origin."""
    r = np.linalg.norm(xyz, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(r > _MIN_RANGE, xyz / r, np.nan)


def doppler_gates(resolution: np.ndarray | float, n: int, cfg: DopplerConfig):
    """Per-point (inlier, moving, noise-floor) thresholds in m/s for ``n`` points from the velocity
    resolution (m/s, scalar or per point) and the config's multiples of it; ValueError if not > 0."""
    res = np.asarray(resolution, dtype=np.float64)
    res = res if res.shape == (n,) else np.broadcast_to(res, (n,))
    if not np.all(res > 0):
        raise ValueError(f"velocity resolution must be positive m/s, got {np.unique(res)}")
    return cfg.inlier_threshold_bins * res, cfg.moving_threshold_bins * res, cfg.noise_floor_bins * res


def sensor_velocity(points: np.ndarray, resolution: float, cfg: DopplerConfig,
                    rng: np.random.Generator) -> DopplerFit:
    """Velocity of one radar in its own frame from its points (N x 5, ``io.events.POINT_COLUMNS``).

    ``resolution``: the chirp's velocity resolution (m/s). ``cfg.single_radar_model`` "3d" solves
    (vx, vy, vz) from 3-point minimal sets, "planar" solves (vx, vy) with vz = 0 from 2 points.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] <= DOPPLER:
        raise ValueError(f"points must be N x 5 (x, y, z, doppler, snr), got {pts.shape}")
    d = unit_directions(pts[:, :3])
    a = -(d if cfg.single_radar_model == "3d" else d[:, :2])
    return robust_linear_fit(a, pts[:, DOPPLER], *doppler_gates(resolution, len(pts), cfg), cfg, rng)


def ego_design(directions: np.ndarray, levers: np.ndarray, lateral: bool) -> np.ndarray:
    """Rows of ``v_r = A @ (v, w[, v_y])`` for static points: unit directions (N, 3) and the
    lever arms (N, 3) m of the radars that saw them, both in ``base_link`` (planar base motion)."""
    dx, dy = directions[:, 0], directions[:, 1]
    cols = [-dx, -(dy * levers[:, 0] - dx * levers[:, 1])]
    if lateral:
        cols.append(-dy)
    return np.column_stack(cols)


def ego_motion(directions: np.ndarray, levers: np.ndarray, doppler: np.ndarray,
               resolution: np.ndarray | float, cfg: DopplerConfig, rng: np.random.Generator,
               prediction: np.ndarray | None = None) -> DopplerFit:
    """Planar base motion (v m/s, w rad/s[, v_y m/s]) from the points of all radars jointly.

    ``directions`` (N, 3) unit radar -> point and ``levers`` (N, 3) m radar position, both in
    ``base_link``; ``doppler`` (N,) m/s; ``resolution`` m/s per point or scalar. ``v_y`` is solved
    only with ``cfg.estimate_lateral`` (else 0: non-holonomic base). ``prediction``: an a-priori
    (v, w[, v_y]) (the wheels') seeding the solve, see :func:`robust_linear_fit`; a (v, w) one predicts
    v_y = 0 for the lateral model (wheels cannot see sideways motion).
    """
    a = ego_design(np.asarray(directions, float), np.asarray(levers, float), cfg.estimate_lateral)
    if prediction is not None and cfg.estimate_lateral and len(prediction) == 2:
        prediction = np.append(np.asarray(prediction, dtype=np.float64), 0.0)
    doppler = np.asarray(doppler, dtype=np.float64)
    return robust_linear_fit(a, doppler, *doppler_gates(resolution, len(doppler), cfg), cfg, rng, prediction)


def radar_resolutions(robot: Robot, cfg: DopplerConfig) -> np.ndarray:
    """Velocity resolution (m/s) of each radar of ``robot`` (config override, else its chirp)."""
    if cfg.velocity_resolution is not None:
        return np.full(len(robot.radars), cfg.velocity_resolution)
    return np.array([robot.radar_model(r.name).velocity_resolution_mps for r in robot.radars])


def ego_motion_from_frames(frames: Sequence[RadarFrame], robot: Robot, cfg: DopplerConfig,
                           rng: np.random.Generator, resolutions: np.ndarray | None = None
                           ) -> tuple[DopplerFit, np.ndarray]:
    """:func:`ego_motion` over radar frames taken close together (one merge period).

    Returns the fit and, per input point (concatenated in frame order), the index of its frame.
    Raises KeyError for a frame of a radar the robot does not have.
    """
    names = [r.name for r in robot.radars]
    res_of = radar_resolutions(robot, cfg) if resolutions is None else np.asarray(resolutions, float)
    dirs, levers, dop, res, frame_of = [], [], [], [], []
    for k, frame in enumerate(frames):
        ext = robot.extrinsic(frame.sensor)
        pts = frame.points
        dirs.append(unit_directions(pts[:, :3]) @ ext[:3, :3].T)
        levers.append(np.broadcast_to(ext[:3, 3], (len(pts), 3)))
        dop.append(pts[:, DOPPLER])
        res.append(np.full(len(pts), res_of[names.index(frame.sensor)]))
        frame_of.append(np.full(len(pts), k))
    if not frames:
        return _refuse(0, np.zeros(0, bool), "too few points: no frames"), np.zeros(0, int)
    fit = ego_motion(np.vstack(dirs), np.vstack(levers), np.concatenate(dop), np.concatenate(res), cfg, rng)
    return fit, np.concatenate(frame_of)


_LEVERS: dict[int, tuple[Robot, np.ndarray]] = {}
_LEVER_CACHE = 8       # robots whose lever arms are kept (a process runs one or a few; bounds memory)


def _levers(robot: Robot) -> np.ndarray:
    """Radar positions (R, 3) m in ``base_link``, built once per robot object (per merged scan
    otherwise); the robot is held with its entry so that its id cannot be reused."""
    hit = _LEVERS.get(id(robot))
    if hit is None or hit[0] is not robot:
        if len(_LEVERS) >= _LEVER_CACHE:
            _LEVERS.clear()
        hit = _LEVERS[id(robot)] = (robot, np.array([robot.extrinsic(r.name)[:3, 3] for r in robot.radars]).reshape(-1, 3))
    return hit[1]


def ego_motion_from_scan(scan: MergedScan, robot: Robot, cfg: DopplerConfig, rng: np.random.Generator,
                         resolutions: np.ndarray | None = None, prediction: np.ndarray | None = None,
                         directions: np.ndarray | None = None) -> DopplerFit:
    """:func:`ego_motion` on a merged scan: directions from each point's ``origin``, lever arms
    from the robot's mounts (``scan.radar`` indexes ``robot.radars``); synthetic points are invalid.
    ``directions``: :func:`scan_directions` of ``scan`` when the caller has them already."""
    levers = _levers(robot)[scan.radar]
    res_of = radar_resolutions(robot, cfg) if resolutions is None else np.asarray(resolutions, float)
    dirs = scan_directions(scan) if directions is None else directions.copy()
    dirs[scan.synthetic] = np.nan
    return ego_motion(dirs, levers.reshape(-1, 3), scan.doppler, res_of[scan.radar], cfg, rng, prediction)


def scan_directions(scan: MergedScan) -> np.ndarray:
    """Unit vectors (N, 3) in ``base_link`` from each point's radar (``origin``) to the point."""
    return unit_directions(scan.points - scan.origin)


def flag_moving(scan: MergedScan, fit: DopplerFit) -> MergedScan:
    """``scan`` with ``moving`` also set where ``fit`` (from :func:`ego_motion_from_scan` on this
    scan) found the Doppler inconsistent with a static world; unchanged when the fit was refused."""
    if len(fit.moving) != len(scan):
        raise ValueError(f"fit has {len(fit.moving)} points, scan has {len(scan)}")
    return replace(scan, moving=scan.moving | fit.moving)


def sensor_velocity_in_base(v_w: np.ndarray, lever: np.ndarray) -> np.ndarray:
    """Velocity (3,) m/s in ``base_link`` of a point at ``lever`` (3,) m for base motion
    ``v_w`` = (v, w) or (v, w, v_y): (v - w l_y, v_y + w l_x, 0)."""
    v, w = float(v_w[0]), float(v_w[1])
    vy = float(v_w[2]) if len(v_w) > 2 else 0.0
    return np.array([v - w * lever[1], vy + w * lever[0], 0.0])
