"""Differential-drive wheel odometry (thesis 3.1.1): integrators, dead reckoning, covariance.

Wheel rates are rad/s (positive drives forward); the body moves as a unicycle with
``v = r (w_r + w_l) / 2`` (m/s) and ``omega = r (w_r - w_l) / b`` (rad/s, CCW positive).
Poses are ``(x, y, yaw)`` arrays in metres and radians, REP-103. An *increment* is a pose
expressed in the frame of the pose it starts from.

Integrators over one step of length ``dt`` at constant ``(v, omega)`` (``phi = omega dt``):

* ``euler``: ``(v dt, 0, phi)`` (thesis eq. 3.1-3.3), first order;
* ``rk2``: ``(v dt cos(phi/2), v dt sin(phi/2), phi)`` (eq. 3.4-3.6), second order;
* ``exact``: the arc ``(v dt sin(phi)/phi, v dt (1 - cos phi)/phi, phi)``. The thesis prints
  eq. 3.7-3.8 without the ``1/omega``; the form used here is written with ``numpy.sinc`` so it is
  smooth through ``omega = 0`` with no branch.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from mmwave_slam.frontend.geometry import compose_increments, relative_pose, wrap_angle  # noqa: F401 (re-exported)
from mmwave_slam.backend.config import KinematicsConfig
from mmwave_slam.backend.wheel_history import WheelHistory
from mmwave_slam.io.events import WheelSpeeds
from mmwave_slam.jit import kernel

Method = Literal["euler", "rk2", "exact"]
METHODS: tuple[str, ...] = ("euler", "rk2", "exact")

#: Below this |phi| (rad) the derivatives of sin(phi)/phi and (1-cos phi)/phi use their Taylor
#: series (truncation error < 1e-16 there); above it the closed forms lose < 1e-12 to rounding.
#: A numerical-analysis constant, not a tunable: both branches agree to machine precision.
_SERIES_PHI = 1e-2
_EPS = float(np.finfo(np.float64).eps)   # what numpy.sinc puts in place of a zero argument
_CODES = {"euler": 0, "rk2": 1, "exact": 2}   # integrator -> int, for the scalar cores (compiled twins)


def _method_code(method: str) -> int:
    code = _CODES.get(method)
    if code is None:
        raise ValueError(f"unknown integrator '{method}' (allowed: {', '.join(METHODS)})")
    return code


def body_rates(w_left, w_right, wheel_radius: float, wheel_base: float) -> tuple[np.ndarray, np.ndarray]:
    """Wheel rates (rad/s) -> forward speed v (m/s) and yaw rate omega (rad/s)."""
    w_left = np.asarray(w_left, dtype=np.float64)
    w_right = np.asarray(w_right, dtype=np.float64)
    return wheel_radius * (w_right + w_left) / 2.0, wheel_radius * (w_right - w_left) / wheel_base


def _arc_factors(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """sin(phi)/phi and (1 - cos phi)/phi, smooth at 0 (numpy.sinc is sin(pi x)/(pi x))."""
    s = np.sinc(phi / np.pi)
    c = np.sin(phi / 2.0) * np.sinc(phi / (2.0 * np.pi))  # 2 sin^2(phi/2) / phi
    return s, c


def _arc_factor_derivatives(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """d/dphi of sin(phi)/phi and (1 - cos phi)/phi (series near 0, closed form elsewhere)."""
    small = np.abs(phi) < _SERIES_PHI
    p = np.where(small, 1.0, phi)  # keeps the closed form finite where the series is used
    ds = np.where(small, -phi / 3.0 + phi**3 / 30.0, (p * np.cos(p) - np.sin(p)) / p**2)
    dc = np.where(small, 0.5 - phi**2 / 8.0 + phi**4 / 144.0, (p * np.sin(p) - 1.0 + np.cos(p)) / p**2)
    return ds, dc


def step_increments(dt, v, omega, method: Method = "exact") -> np.ndarray:
    """Per-step increments ``(..., 3)`` = (dx, dy, dyaw) in the frame at the start of each step.

    ``dt`` (s), ``v`` (m/s), ``omega`` (rad/s) broadcast against each other.
    """
    dt, v, omega = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (dt, v, omega)))
    phi = omega * dt
    dist = v * dt
    if method == "euler":
        dx, dy = dist, np.zeros_like(dist)
    elif method == "rk2":
        dx, dy = dist * np.cos(phi / 2.0), dist * np.sin(phi / 2.0)
    elif method == "exact":
        s, c = _arc_factors(phi)
        dx, dy = dist * s, dist * c
    else:
        raise ValueError(f"unknown integrator '{method}' (allowed: {', '.join(METHODS)})")
    return np.stack([dx, dy, phi], axis=-1)


def step_jacobians(dt, v, omega, method: Method = "exact") -> np.ndarray:
    """``(..., 3, 2)`` derivatives of :func:`step_increments` with respect to (v, omega)."""
    dt, v, omega = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (dt, v, omega)))
    phi = omega * dt
    jac = np.zeros(dt.shape + (3, 2))
    if method == "euler":
        jac[..., 0, 0] = dt
    elif method == "rk2":
        jac[..., 0, 0] = dt * np.cos(phi / 2.0)
        jac[..., 1, 0] = dt * np.sin(phi / 2.0)
        jac[..., 0, 1] = -v * dt**2 * np.sin(phi / 2.0) / 2.0
        jac[..., 1, 1] = v * dt**2 * np.cos(phi / 2.0) / 2.0
    elif method == "exact":
        s, c = _arc_factors(phi)
        ds, dc = _arc_factor_derivatives(phi)
        jac[..., 0, 0] = dt * s
        jac[..., 1, 0] = dt * c
        jac[..., 0, 1] = v * dt**2 * ds
        jac[..., 1, 1] = v * dt**2 * dc
    else:
        raise ValueError(f"unknown integrator '{method}' (allowed: {', '.join(METHODS)})")
    jac[..., 2, 1] = dt
    return jac




def step_pose(pose, dt: float, v: float, omega: float, method: Method = "exact") -> tuple[float, float, float]:
    """``pose`` (x m, y m, yaw rad, in any frame) moved by one step of ``dt`` s at (v m/s, omega rad/s).

    The scalar twin of ``compose_increments(step_increments(dt, v, omega, method)[None], pose)[-1]``
    for one step: the same IEEE operations in the same order with ``math`` in place of numpy
    (bit-identical wherever ``math.sin/cos`` equal ``numpy.sin/cos``; tests/test_kinematics.py
    checks it), ~20x cheaper per call. Yaw is not wrapped.
    """
    return _step(float(pose[0]), float(pose[1]), float(pose[2]), dt, v, omega, _method_code(method))


def _step(x: float, y: float, yaw: float, dt: float, v: float, omega: float, code: int) -> tuple[float, float, float]:
    """:func:`step_pose` on scalars, integrator by ``_CODES``; plain Python, compiled twin :func:`_step_k`."""
    phi = omega * dt
    dist = v * dt
    if code == 2:
        a = math.pi * (phi / math.pi)                # numpy.sinc(phi / pi), its zero guard included
        a = a if a else _EPS
        b = math.pi * (phi / (2.0 * math.pi))
        b = b if b else _EPS
        dx, dy = dist * (math.sin(a) / a), dist * (math.sin(phi / 2.0) * (math.sin(b) / b))
    elif code == 1:
        dx, dy = dist * math.cos(phi / 2.0), dist * math.sin(phi / 2.0)
    else:
        dx, dy = dist, 0.0
    c, s = math.cos(yaw + 0.0), math.sin(yaw + 0.0)
    return x + (c * dx - s * dy), y + (s * dx + c * dy), yaw + phi


_step_k = kernel(_step)    # the same code compiled, for the covariance kernel (identity without JIT)


def integrate(dt, v, omega, method: Method = "exact", start=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Dead-reckon a sequence of steps (dt s, v m/s, omega rad/s, last axis = time).

    Returns poses ``(..., N + 1, 3)``, the first being ``start`` (x m, y m, yaw rad).
    """
    return compose_increments(step_increments(dt, v, omega, method), start)






def tangent_covariance(increment, cov) -> np.ndarray:
    """Covariance of (dx, dy, dyaw) in the start frame -> in the tangent space of the increment.

    gtsam's ``BetweenFactorPose2`` noise perturbs the measured increment on the right
    (``z * Expmap(xi)``), i.e. in the frame of the end pose: rotate x, y by ``-dyaw``.
    """
    yaw = float(np.asarray(increment)[2])
    rot = np.eye(3)
    rot[:2, :2] = [[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]]
    return rot @ np.asarray(cov) @ rot.T


@kernel
def _step_jacobian(dt: float, v: float, omega: float, code: int) -> tuple[float, float, float, float]:
    """Scalar :func:`step_jacobians` of one step (integrator by ``_CODES``): d(dx, dy)/dv and
    d(dx, dy)/domega (d dyaw/domega = dt)."""
    phi = omega * dt
    if code == 2:
        a = math.pi * (phi / math.pi)                # _arc_factors via numpy.sinc, its zero guard included
        a = a if a else _EPS
        h = math.pi * (phi / (2.0 * math.pi))
        h = h if h else _EPS
        s, c = math.sin(a) / a, math.sin(phi / 2.0) * (math.sin(h) / h)
        if abs(phi) < _SERIES_PHI:                   # _arc_factor_derivatives
            ds, dc = -phi / 3.0 + phi**3 / 30.0, 0.5 - phi**2 / 8.0 + phi**4 / 144.0
        else:
            ds, dc = (phi * math.cos(phi) - math.sin(phi)) / phi**2, (phi * math.sin(phi) - 1.0 + math.cos(phi)) / phi**2
        return dt * s, dt * c, v * dt * dt * ds, v * dt * dt * dc
    if code == 1:
        ch, sh = math.cos(phi / 2.0), math.sin(phi / 2.0)
        return dt * ch, dt * sh, -v * dt * dt * sh / 2.0, v * dt * dt * ch / 2.0
    return dt, 0.0, 0.0, 0.0


def increment_covariance(dt, w_left, w_right, wheel_radius: float, wheel_base: float,
                         noise_density: float, slip_variance: float,
                         method: Method = "exact") -> tuple[np.ndarray, np.ndarray]:
    """Increment and its covariance over steps of held wheel rates (rad/s), first-order propagation.

    Each wheel's measured rate carries white noise of variance ``(noise_density**2 +
    slip_variance * |w|) / dt`` per step (density in rad/s/sqrt(Hz), slip in rad^2 per rad of
    travel). Returns ``(dx, dy, dyaw)`` in the frame at the start and its 3 x 3 covariance
    there (m^2, m rad, rad^2). With ``P_n`` the end pose, a step's increment enters through
    ``[[1, 0, -(y_n - y_k+1)], [0, 1, x_n - x_k+1], [0, 0, 1]] @ blkdiag(R(yaw_k), 1)``.
    One compiled kernel of scalar loops (a call covers a few to a few tens of encoder steps, where
    numpy's per-call overhead dominated); the poses are :func:`step_pose` chained from the origin,
    bit-identical to :func:`integrate`; tests/test_kinematics.py checks the covariance against
    step_jacobians.
    """
    return _increment_covariance_lists(np.asarray(dt, dtype=np.float64).reshape(-1).tolist(),
                                       np.asarray(w_left, dtype=np.float64).reshape(-1).tolist(),
                                       np.asarray(w_right, dtype=np.float64).reshape(-1).tolist(),
                                       float(wheel_radius), float(wheel_base), noise_density,
                                       slip_variance, method)


def _increment_covariance_lists(dts: list[float], wls: list[float], wrs: list[float], r: float, b: float,
                                noise_density: float, slip_variance: float,
                                method: Method) -> tuple[np.ndarray, np.ndarray]:
    """:func:`increment_covariance` on Python lists of floats (steps dt s, wheel rates rad/s)."""
    if not len(dts) == len(wls) == len(wrs):
        raise ValueError(f"steps and wheel rates differ in length: {len(dts)}, {len(wls)}, {len(wrs)}")
    end, cov = _increment_covariance_kernel(np.array(dts, dtype=np.float64), np.array(wls, dtype=np.float64),
                                            np.array(wrs, dtype=np.float64), r, b, float(noise_density) ** 2,
                                            float(slip_variance), _method_code(method))
    end[2] = wrap_angle(end[2])
    return end, cov


@kernel
def _increment_covariance_kernel(dts, wls, wrs, r, b, nd2, slip_variance, code):
    """:func:`increment_covariance` (noise density squared ``nd2``, integrator by ``_CODES``); the end
    yaw is not wrapped."""
    n = len(dts)
    px, py, pyaw = np.zeros(n + 1), np.zeros(n + 1), np.zeros(n + 1)
    vs, oms = np.empty(n), np.empty(n)
    for k in range(n):
        vs[k], oms[k] = r * (wrs[k] + wls[k]) / 2.0, r * (wrs[k] - wls[k]) / b
        px[k + 1], py[k + 1], pyaw[k + 1] = _step_k(px[k], py[k], pyaw[k], dts[k], vs[k], oms[k], code)
    xn, yn = px[n], py[n]
    half_r, neg_dw, pos_dw = r / 2.0, -r / b, r / b
    cov = np.zeros((3, 3))
    for k in range(n):
        h = dts[k]
        if not h > 0:
            continue
        a0, a1, b0, b1 = _step_jacobian(h, vs[k], oms[k], code)      # d(dx, dy)/dv, d(dx, dy)/domega
        cy, sy = math.cos(pyaw[k]), math.sin(pyaw[k])
        lx, ly = xn - px[k + 1], yn - py[k + 1]
        for wheel in range(2):          # each wheel's column (left: dv = r/2, dw = -r/b; right: dw = +r/b)
            rate, dw = (wls[k], neg_dw) if wheel == 0 else (wrs[k], pos_dw)
            jx, jy, jt = a0 * half_r + b0 * dw, a1 * half_r + b1 * dw, h * dw
            gx, gy = cy * jx - sy * jy - ly * jt, sy * jx + cy * jy + lx * jt
            var = (nd2 + slip_variance * abs(rate)) / h
            vgx, vgy = var * gx, var * gy
            cov[0, 0] += vgx * gx
            cov[0, 1] += vgx * gy
            cov[0, 2] += vgx * jt
            cov[1, 1] += vgy * gy
            cov[1, 2] += vgy * jt
            cov[2, 2] += var * jt * jt
    cov[1, 0], cov[2, 0], cov[2, 1] = cov[0, 1], cov[0, 2], cov[1, 2]
    end = np.empty(3)
    end[0], end[1], end[2] = xn, yn, pyaw[n]
    return end, cov


class WheelOdometry:
    """Dead reckoning from :class:`~mmwave_slam.io.events.WheelSpeeds` messages.

    The pose is (0, 0, 0) in ``odom`` at the first message. Between messages the wheel rate is
    held (``hold="zoh"``: the latest message's rate until the next one) or averaged
    (``hold="mean"``: the mean of the two messages, the trapezoidal rule on wheel angles).
    After the last message its rate is held for at most ``max_hold`` seconds. Messages not after
    the previous one or with non-finite rates are dropped and counted in :attr:`dropped`.
    """

    def __init__(self, wheel_radius: float, wheel_base: float, config: KinematicsConfig | None = None):
        if not (wheel_radius > 0 and wheel_base > 0):
            raise ValueError(f"wheel_radius and wheel_base must be > 0, got {wheel_radius}, {wheel_base}")
        self.wheel_radius = float(wheel_radius)
        self.wheel_base = float(wheel_base)
        self.config = config or KinematicsConfig()
        self.dropped: dict[str, int] = {"not_after_previous": 0, "non_finite": 0}
        # messages (t, rates) and the pose at each; the old ones spilled to a scratch file
        self.history = WheelHistory(self.config.history_in_memory)

    @classmethod
    def from_robot(cls, robot, config: KinematicsConfig | None = None) -> "WheelOdometry":
        """Build from a :class:`~mmwave_slam.configs.robot.Robot` (its ``drive`` geometry)."""
        return cls(robot.drive.wheel_radius, robot.drive.wheel_base, config)

    def __len__(self) -> int:
        return len(self.history)

    @property
    def t_start(self) -> float:
        self._require_data()
        return self.history.first_t

    @property
    def t_end(self) -> float:
        """Time of the last accepted message (s)."""
        self._require_data()
        return self.history.t[-1]

    def add(self, msg: WheelSpeeds) -> bool:
        """Consume one message; returns False (and counts it) when it is dropped."""
        if not (math.isfinite(msg.t) and math.isfinite(msg.left) and math.isfinite(msg.right)):
            self.dropped["non_finite"] += 1
            return False
        h = self.history
        if h.t and msg.t <= h.t[-1]:
            self.dropped["not_after_previous"] += 1
            return False
        if h.t:
            wl, wr = self._interval_rates(len(h) - 1, (msg.left, msg.right))
            pose = self._step(h.last_pose(), float(msg.t) - h.t[-1], wl, wr)
        else:
            pose = (0.0, 0.0, 0.0)
        h.append(float(msg.t), (float(msg.left), float(msg.right)), pose)
        return True

    def pose(self, t: float) -> np.ndarray:
        """Pose (x m, y m, yaw rad, yaw not wrapped) in ``odom`` at time ``t`` (s)."""
        self._check_time(t)
        h = self.history
        k = h.bisect(t) - 1
        tk = h.time(k)
        if t == tk:
            return np.array(h.pose(k))
        # [t_k, t] is one held-rate step: the scalar closed form (step_pose), no numpy per call
        wl, wr = self._interval_rates(k, h.rates(k + 1) if k + 1 < len(h) else None)
        return np.array(self._step(h.pose(k), t - tk, wl, wr))

    def increment(self, t0: float, t1: float) -> np.ndarray:
        """(dx, dy, dyaw) from ``t0`` to ``t1`` in the frame of the pose at ``t0``."""
        return relative_pose(self.pose(t0), self.pose(t1))

    def increment_with_covariance(self, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
        """Increment from ``t0`` to ``t1`` (frame of the pose at ``t0``) and its 3 x 3 covariance.

        The covariance propagates the configured wheel-rate noise through the integrator's
        Jacobians (:func:`increment_covariance`); it is zero for ``t0 == t1``.
        """
        if t1 < t0:
            raise ValueError(f"increment needs t1 >= t0, got t0={t0:.6f} s, t1={t1:.6f} s")
        self._check_time(t0)
        self._check_time(t1)
        cfg = self.config
        dt, wl, wr = self._segment_lists(t0, t1)
        return _increment_covariance_lists(dt, wl, wr, self.wheel_radius, self.wheel_base,
                                           cfg.wheel_rate_noise_density, cfg.wheel_slip_variance,
                                           cfg.integrator)

    # --- internals --------------------------------------------------------------------------

    def _step(self, pose, dt: float, wl: float, wr: float) -> tuple[float, float, float]:
        """``pose`` moved by ``dt`` s of held wheel rates (rad/s); the scalar :func:`body_rates`."""
        r = self.wheel_radius
        v, omega = r * (wr + wl) / 2.0, r * (wr - wl) / self.wheel_base
        return step_pose(pose, dt, v, omega, self.config.integrator)

    def _interval_rates(self, k: int, following: tuple[float, float] | None) -> tuple[float, float]:
        """Wheel rates held on [t_k, t_k+1) (``following`` = the rates of message k + 1, if any)."""
        wl, wr = self.history.rates(k)
        if self.config.hold == "mean" and following is not None:
            return (wl + following[0]) / 2.0, (wr + following[1]) / 2.0
        return wl, wr

    def _segment_lists(self, t0: float, t1: float) -> tuple[list[float], list[float], list[float]]:
        """Steps (dt s, w_left, w_right rad/s) covering [t0, t1], split at message times; Python lists
        (a call covers a few encoder steps, where numpy's per-call overhead dominated)."""
        h = self.history
        i0 = h.bisect(t0)
        i1 = max(h.bisect(t1), i0)
        knots = [float(t0)]
        if t1 > t0:
            knots += h.times(i0, i1)
            if knots[-1] != t1:
                knots.append(float(t1))
        first, n = i0 - 1, len(h)
        dt, wl, wr = [], [], []
        for j in range(len(knots) - 1):
            k = first + j
            a, b = self._interval_rates(k, h.rates(k + 1) if k + 1 < n else None)
            dt.append(knots[j + 1] - knots[j])
            wl.append(float(a))
            wr.append(float(b))
        return dt, wl, wr

    def _require_data(self) -> None:
        if not self.history.t:
            raise ValueError("no wheel-speed message received yet")

    def _check_time(self, t: float) -> None:
        self._require_data()
        h = self.history
        if not math.isfinite(t) or t < h.first_t or t > h.t[-1] + self.config.max_hold:
            raise ValueError(
                f"no wheel odometry at t={t:.6f} s: messages cover {h.first_t:.6f}-{h.t[-1]:.6f} s "
                f"(+{self.config.max_hold} s hold)")
