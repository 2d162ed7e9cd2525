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
angular spread, or too small a consensus. All randomness comes from the generator passed in. The
solver itself (:class:`DopplerFit`, :func:`robust_linear_fit`, :func:`normal_solve`) lives in
``frontend/doppler_fit.py``; per-point loops here (directions, design rows, gates) are compiled kernels
(``mmwave_slam.jit``), and :class:`ScanEgoMotion` keeps what is fixed per radar (lever arms, gates).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Sequence

import numpy as np

from mmwave_slam.configs.robot import Robot
from mmwave_slam.frontend.config import DopplerConfig
from mmwave_slam.frontend.scan import MergedScan
from mmwave_slam.frontend.doppler_fit import (DopplerFit, _minimal_solves, _refuse, _robust_fit,  # noqa: F401
                                              _settings, normal_solve, robust_linear_fit)
from mmwave_slam.io.events import DOPPLER, RadarFrame
from mmwave_slam.jit import kernel

_MIN_RANGE = 1e-6      # m: a point closer than this has no direction (numerical guard, not a tunable)


@kernel
def _unit_rows(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Unit vectors (N, 3) from ``origin`` (N, 3; or (0, 3): the zero vector) to ``points`` (N, 3);
    NaN rows closer than ``_MIN_RANGE`` (or non-finite)."""
    out = np.empty((points.shape[0], 3))
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        if origin.shape[0]:
            x, y, z = x - origin[i, 0], y - origin[i, 1], z - origin[i, 2]
        r = math.sqrt(x * x + y * y + z * z)
        if r > _MIN_RANGE:
            out[i, 0], out[i, 1], out[i, 2] = x / r, y / r, z / r
        else:
            out[i, 0] = out[i, 1] = out[i, 2] = np.nan
    return out


def unit_directions(xyz: np.ndarray) -> np.ndarray:
    """Unit vectors (N, 3) towards points ``xyz`` (N, 3) m; NaN rows for points at the origin."""
    xyz = np.ascontiguousarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"points must be N x 3, got {xyz.shape}")
    return _unit_rows(xyz, np.zeros((0, 3)))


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


@kernel
def _design_row(a: np.ndarray, i: int, dx: float, dy: float, lx: float, ly: float) -> None:
    """Row ``i`` of :func:`ego_design` (2 or 3 columns) for direction (dx, dy) and lever arm (lx, ly)."""
    a[i, 0] = -dx
    a[i, 1] = -(dy * lx - dx * ly)
    if a.shape[1] > 2:
        a[i, 2] = -dy


@kernel
def _design(directions: np.ndarray, levers: np.ndarray, lateral: bool) -> np.ndarray:
    out = np.empty((directions.shape[0], 3 if lateral else 2))
    for i in range(directions.shape[0]):
        _design_row(out, i, directions[i, 0], directions[i, 1], levers[i, 0], levers[i, 1])
    return out


def ego_design(directions: np.ndarray, levers: np.ndarray, lateral: bool) -> np.ndarray:
    """Rows of ``v_r = A @ (v, w[, v_y])`` for static points: unit directions (N, 3) and the
    lever arms (N, 3) m of the radars that saw them, both in ``base_link`` (planar base motion)."""
    d, lev = np.ascontiguousarray(directions, dtype=np.float64), np.ascontiguousarray(levers, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] < 2 or lev.ndim != 2 or lev.shape[1] < 2 or len(lev) != len(d):
        raise ValueError(f"directions and levers must be N x 3 alike, got {d.shape} and {lev.shape}")
    return _design(d, lev, bool(lateral))


def _full_prediction(prediction: np.ndarray | None, cfg: DopplerConfig) -> np.ndarray | None:
    """A (v, w) prediction extended by v_y = 0 for the lateral model (wheels cannot see sideways)."""
    if prediction is not None and cfg.estimate_lateral and len(prediction) == 2:
        return np.append(np.asarray(prediction, dtype=np.float64), 0.0)
    return prediction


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
    a = ego_design(directions, levers, cfg.estimate_lateral)
    doppler = np.asarray(doppler, dtype=np.float64)
    return robust_linear_fit(a, doppler, *doppler_gates(resolution, len(doppler), cfg), cfg, rng,
                             _full_prediction(prediction, cfg))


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


@kernel
def _scan_rows(directions: np.ndarray, radar: np.ndarray, synthetic: np.ndarray, levers: np.ndarray,
               gates: np.ndarray, lateral: bool):
    """Design rows (N, p) of a merged scan (NaN for synthetic points) and its per-point gates (3, N)
    from the per-radar lever arms (R, 3) and gates (R, 3); ``radar`` indexes them as numpy would
    (negative from the end). Returns (rows, gates, False), or True last when an index is out of range."""
    n, n_radars = directions.shape[0], levers.shape[0]
    a, g = np.empty((n, 3 if lateral else 2)), np.empty((3, n))
    for i in range(n):
        k = radar[i] + n_radars if radar[i] < 0 else radar[i]
        if k < 0 or k >= n_radars:
            return a, g, True
        if synthetic[i]:
            _design_row(a, i, np.nan, np.nan, levers[k, 0], levers[k, 1])
        else:
            _design_row(a, i, directions[i, 0], directions[i, 1], levers[k, 0], levers[k, 1])
        g[0, i], g[1, i], g[2, i] = gates[k, 0], gates[k, 1], gates[k, 2]
    return a, g, False


class ScanEgoMotion:
    """:func:`ego_motion` on merged scans of one robot, with its radars' lever arms and gates built
    once: ``resolutions`` (R,) m/s per radar (default :func:`radar_resolutions`); ValueError if not > 0."""

    def __init__(self, robot: Robot, cfg: DopplerConfig, resolutions: np.ndarray | None = None):
        self.cfg = cfg
        self.levers = np.ascontiguousarray(_levers(robot), dtype=np.float64)
        res = radar_resolutions(robot, cfg) if resolutions is None else np.asarray(resolutions, dtype=np.float64)
        self.gates = np.ascontiguousarray(np.column_stack(doppler_gates(res, len(res), cfg)).reshape(-1, 3))
        self.settings = _settings(cfg, 3 if cfg.estimate_lateral else 2)

    def __call__(self, scan: MergedScan, rng: np.random.Generator, prediction: np.ndarray | None = None,
                 directions: np.ndarray | None = None) -> DopplerFit:
        """The fit of ``scan`` (see :func:`ego_motion_from_scan`)."""
        dirs = scan_directions(scan) if directions is None else np.ascontiguousarray(directions, dtype=np.float64)
        if dirs.shape != (len(scan), 3):
            raise ValueError(f"directions must be {len(scan)} x 3 (the scan's points), got {dirs.shape}")
        a, gates, bad = _scan_rows(dirs, np.ascontiguousarray(scan.radar), np.ascontiguousarray(scan.synthetic),
                                   self.levers, self.gates, bool(self.cfg.estimate_lateral))
        if bad:
            raise IndexError(f"scan.radar indexes {len(self.levers)} radars, got {np.unique(scan.radar)}")
        return _robust_fit(a, scan.doppler, gates, self.cfg, self.settings, rng, _full_prediction(prediction, self.cfg))


def ego_motion_from_scan(scan: MergedScan, robot: Robot, cfg: DopplerConfig, rng: np.random.Generator,
                         resolutions: np.ndarray | None = None, prediction: np.ndarray | None = None,
                         directions: np.ndarray | None = None) -> DopplerFit:
    """:func:`ego_motion` on a merged scan: directions from each point's ``origin``, lever arms
    from the robot's mounts (``scan.radar`` indexes ``robot.radars``); synthetic points are invalid.
    ``directions``: :func:`scan_directions` of ``scan`` when the caller has them already (not modified).
    A caller solving many scans keeps a :class:`ScanEgoMotion` instead."""
    return ScanEgoMotion(robot, cfg, resolutions)(scan, rng, prediction, directions)


def scan_directions(scan: MergedScan) -> np.ndarray:
    """Unit vectors (N, 3) in ``base_link`` from each point's radar (``origin``) to the point."""
    return _unit_rows(np.ascontiguousarray(scan.points, dtype=np.float64),
                      np.ascontiguousarray(scan.origin, dtype=np.float64))


def flag_moving(scan: MergedScan, fit: DopplerFit) -> MergedScan:
    """``scan`` with ``moving`` also set where ``fit`` (from :func:`ego_motion_from_scan` on this
    scan) found the Doppler inconsistent with a static world; ``scan`` itself when the fit flagged no
    point (e.g. it was refused)."""
    if len(fit.moving) != len(scan):
        raise ValueError(f"fit has {len(fit.moving)} points, scan has {len(scan)}")
    if not fit.moving.any():
        return scan
    return replace(scan, moving=scan.moving | fit.moving)


def sensor_velocity_in_base(v_w: np.ndarray, lever: np.ndarray) -> np.ndarray:
    """Velocity (3,) m/s in ``base_link`` of a point at ``lever`` (3,) m for base motion
    ``v_w`` = (v, w) or (v, w, v_y): (v - w l_y, v_y + w l_x, 0)."""
    v, w = float(v_w[0]), float(v_w[1])
    vy = float(v_w[2]) if len(v_w) > 2 else 0.0
    return np.array([v - w * lever[1], vy + w * lever[0], 0.0])
