"""Online wheel-odometry calibration: translation and yaw scales of the wheel increments.

Model (per step, frame of the earlier pose): the true translation is ``k_t * (dx, dy)`` of the wheel
increment and the true yaw change ``k_yaw * dyaw``. A wrong wheel radius ``r (1 + e_r)`` gives
``k_t = k_yaw = 1 + e_r``; a wrong wheel base ``b (1 + e_b)`` gives ``k_yaw = 1 / (1 + e_b)``, so
``k_yaw = (1 + e_r) / (1 + e_b)`` in general (docs/backend.md "Wheel calibration"). Measurements:
ICP steps (:meth:`WheelCalibration.update`) and Doppler ego-velocities
(:meth:`WheelCalibration.update_velocity`), each ``m = k * w + n``,
``n ~ N(0, C_m + floor + k^2 C_wheel)``, in a recursive weighted least squares (information form):

* each accepted measurement adds ``w^T L w`` (L the inverse residual covariance) to the information of
  ``k``, i.e. only the sensor's information along the direction of motion counts; ICP steps whose
  forward sigma exceeds ``max_icp_forward_sigma`` (a featureless corridor) are skipped and counted;
* a chi^2 gate against the current estimate (and its own uncertainty) drops outliers (counted);
* after ``min_samples`` the stated covariances are rescaled by the a posteriori variance factor;
* a scale is *applied* (:meth:`WheelCalibration.apply`) once its sigma is below the confidence limit;
  before that the increments pass unchanged. Which source feeds which scale is configurable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mmwave_slam.backend.config import WheelCalibrationConfig
from mmwave_slam.frontend.icp import IcpStep


@dataclass
class ScaleState:
    """One scale in information form. The data sums use the stated measurement covariances; the
    variance factor ``chi2 / (dof - 1)`` of the accepted residuals rescales them (the a posteriori
    variance of unit weight: the ICP and Doppler covariances are conservative, by ~3-10x)."""

    prior_information: float
    prior_vector: float
    min_samples: int
    min_factor: float
    s_ww: float = 0.0          # sum w^T L w (data information before the variance factor)
    s_wm: float = 0.0          # sum w^T L m
    s_mm: float = 0.0          # sum m^T L m
    dof: int = 0               # measurement dimensions accepted
    accepted: int = 0
    outliers: int = 0
    degenerate: int = 0                     # ICP steps too weakly constrained to be used
    confident_since: float | None = None    # s, time the scale was first applied

    @property
    def factor(self) -> float:
        """Variance factor of the data (1 until ``min_samples`` steps were accepted)."""
        if self.accepted < self.min_samples or self.s_ww <= 0:
            return 1.0
        k = self.s_wm / self.s_ww
        chi2 = max(self.s_mm - 2 * k * self.s_wm + k * k * self.s_ww, 0.0)
        return max(chi2 / max(self.dof - 1, 1), self.min_factor)

    def moments(self) -> tuple[float, float, float]:
        """(:attr:`factor`, :attr:`information`, :attr:`estimate`), the factor computed once."""
        f = self.factor
        info = self.prior_information + self.s_ww / f
        return f, info, (self.prior_vector + self.s_wm / f) / info

    @property
    def information(self) -> float:
        return self.moments()[1]

    @property
    def estimate(self) -> float:
        return self.moments()[2]

    @property
    def sigma(self) -> float:
        return float(np.sqrt(1.0 / self.information))


def _prior(scale: float, sigma: float, cfg: WheelCalibrationConfig) -> ScaleState:
    info = 1.0 / sigma ** 2
    return ScaleState(info, scale * info, cfg.min_samples, cfg.min_variance_factor)


class WheelCalibration:
    """Recursive estimate of the wheel translation scale ``k_t`` and yaw scale ``k_yaw`` (unitless;
    true = k * measured by the wheels) from ICP steps; applies them to wheel increments."""

    def __init__(self, config: WheelCalibrationConfig | None = None):
        self.config = cfg = config or WheelCalibrationConfig()
        self.translation = _prior(cfg.prior_scale, cfg.prior_sigma, cfg)
        self.yaw = _prior(cfg.yaw_prior_scale, cfg.yaw_prior_sigma, cfg)
        self._floor = np.diag(np.square(np.asarray(cfg.icp_sigma_floor, dtype=np.float64)))

    # --- estimation --------------------------------------------------------------------------

    def update(self, wheel_delta, wheel_cov, step: IcpStep | None, t: float) -> None:
        """Use one candidate step: ``wheel_delta`` (dx m, dy m, dyaw rad) and ``wheel_cov`` (3 x 3) are
        the RAW wheel increment (frame of the earlier candidate), ``step`` the ICP step over the same
        interval (used only when ``ok`` and constrained along the motion), ``t`` its end time (s)."""
        cfg = self.config
        if not cfg.enabled or not (cfg.icp_translation or cfg.icp_yaw) or step is None or not step.ok:
            return
        w = np.asarray(wheel_delta, dtype=np.float64)
        cw = np.asarray(wheel_cov, dtype=np.float64)
        ci = np.asarray(step.covariance, dtype=np.float64)
        icp = np.asarray(step.delta, dtype=np.float64)
        if not (np.isfinite(w).all() and np.isfinite(cw).all() and np.isfinite(ci).all() and np.isfinite(icp).all()):
            return
        travel = float(np.hypot(w[0], w[1]))
        if cfg.icp_translation and travel >= cfg.min_translation:
            u = w[:2] / travel
            if float(u @ ci[:2, :2] @ u) > cfg.max_icp_forward_sigma ** 2:
                self.translation.degenerate += 1
            else:
                self._add(self.translation, w[:2], icp[:2], ci[:2, :2] + self._floor[:2, :2], cw[:2, :2],
                          cfg.gate_chi2_2dof, t)
        if cfg.estimate_yaw and cfg.icp_yaw and abs(w[2]) >= cfg.min_rotation:
            if ci[2, 2] > cfg.max_icp_yaw_sigma ** 2:
                self.yaw.degenerate += 1
            else:
                self._add(self.yaw, w[2:], icp[2:], ci[2:, 2:] + self._floor[2:, 2:], cw[2:, 2:],
                          cfg.gate_chi2_1dof, t)

    def update_velocity(self, wheel_velocity, wheel_cov, doppler, doppler_cov, t: float, yaw: bool = True) -> None:
        """Use one Doppler ego-motion solve: ``doppler`` (v m/s, w rad/s) of ``base_link`` with its
        2 x 2 covariance, ``wheel_velocity`` the RAW wheel (v, w) over the same frames with its
        covariance, ``t`` the scan time (s). Forward speed feeds ``k_t``, yaw rate ``k_yaw`` (never with
        ``yaw=False``: a speed-only solve whose w is the wheels' own)."""
        cfg = self.config
        if not cfg.enabled:
            return
        w = np.asarray(wheel_velocity, dtype=np.float64)[:2].tolist()
        cw = np.asarray(wheel_cov, dtype=np.float64)[:2, :2].tolist()
        d = np.asarray(doppler, dtype=np.float64)[:2].tolist()
        cd = np.asarray(doppler_cov, dtype=np.float64)[:2, :2].tolist()
        if not all(map(math.isfinite, (*w, *cw[0], *cw[1], *d, *cd[0], *cd[1]))):
            return
        floor = cfg.doppler_sigma_floor
        if cfg.doppler_translation and abs(w[0]) >= cfg.min_speed:
            self._add_scalar(self.translation, w[0], d[0], cd[0][0] + floor[0] ** 2, cw[0][0], cfg.gate_chi2_1dof, t)
        if yaw and cfg.estimate_yaw and cfg.doppler_yaw and abs(w[1]) >= cfg.min_yaw_rate:
            self._add_scalar(self.yaw, w[1], d[1], cd[1][1] + floor[1] ** 2, cw[1][1], cfg.gate_chi2_1dof, t)

    def _add(self, s: ScaleState, w: np.ndarray, meas: np.ndarray, meas_cov: np.ndarray, wheel_cov: np.ndarray,
             gate: float, t: float) -> None:
        """Weighted least-squares update of ``meas = k w + n`` (n ~ N(0, meas_cov + k^2 wheel_cov))
        with a chi^2 gate on the residual that includes the estimate's own uncertainty."""
        if len(w) == 1:
            self._add_scalar(s, float(w[0]), float(meas[0]), float(meas_cov[0, 0]), float(wheel_cov[0, 0]), gate, t)
            return
        f, info, k = s.moments()
        resid_cov = meas_cov + k ** 2 * wheel_cov
        resid = meas - k * w
        gate_cov = f * resid_cov + np.outer(w, w) / info
        if float(resid @ np.linalg.solve(gate_cov, resid)) > gate:
            s.outliers += 1
            return
        lam_w = np.linalg.solve(resid_cov, w)
        self._accept(s, float(w @ lam_w), float(meas @ lam_w), float(meas @ np.linalg.solve(resid_cov, meas)), len(w), t)

    def _add_scalar(self, s: ScaleState, w: float, meas: float, meas_var: float, wheel_var: float, gate: float,
                    t: float) -> None:
        """:meth:`_add` of one dimension, in scalars (the Doppler samples: one per merged frame)."""
        f, info, k = s.moments()
        resid_var = meas_var + k ** 2 * wheel_var
        resid = meas - k * w
        if resid * (resid / (f * resid_var + w * w / info)) > gate:
            s.outliers += 1
            return
        lam_w = w / resid_var
        self._accept(s, w * lam_w, meas * lam_w, meas * (meas / resid_var), 1, t)

    def _accept(self, s: ScaleState, ww: float, wm: float, mm: float, dof: int, t: float) -> None:
        """Add one accepted measurement's ``w^T L w``, ``w^T L m``, ``m^T L m`` and dimensions to ``s``."""
        s.s_ww += ww
        s.s_wm += wm
        s.s_mm += mm
        s.dof += dof
        s.accepted += 1
        self._mark(s, t)

    def _mark(self, s: ScaleState, t: float) -> None:
        if s.confident_since is None and self._usable(s):
            s.confident_since = float(t)

    def _usable(self, s: ScaleState) -> bool:
        cfg = self.config
        limit = cfg.confident_sigma if s is self.translation else cfg.yaw_confident_sigma
        return (cfg.enabled and s.accepted >= cfg.min_samples and s.sigma <= limit
                and abs(s.estimate - 1.0) <= cfg.max_deviation)

    # --- application -------------------------------------------------------------------------

    def scales(self) -> tuple[float, float, float, float]:
        """(k_t, var k_t, k_yaw, var k_yaw) applied right now: (1, 0, 1, 0) for a scale not yet confident."""
        kt, vt = (self.translation.estimate, self.translation.sigma ** 2) if self._usable(self.translation) else (1.0, 0.0)
        ky, vy = (self.yaw.estimate, self.yaw.sigma ** 2) if (self.config.estimate_yaw and self._usable(self.yaw)) else (1.0, 0.0)
        return kt, vt, ky, vy

    def apply(self, delta, cov) -> tuple[np.ndarray, np.ndarray]:
        """Calibrated wheel increment (dx m, dy m, dyaw rad) and covariance (3 x 3), same frame, with
        the scales applied right now (:func:`scale_increment` of :meth:`scales`)."""
        return scale_increment(delta, cov, *self.scales())

    def report(self) -> dict[str, float | int | None]:
        """Estimates, 1-sigmas, step counts and the time (s) each scale was first applied (JSON-able)."""
        t, y = self.translation, self.yaw
        kt, _, ky, _ = self.scales()
        return {"enabled": self.config.enabled,
                "translation_scale": t.estimate, "translation_sigma": t.sigma, "translation_applied": kt,
                "translation_steps": t.accepted, "translation_outliers": t.outliers,
                "translation_variance_factor": t.factor,
                "translation_degenerate": t.degenerate,
                "translation_confident_since_s": t.confident_since,
                "yaw_scale": y.estimate, "yaw_sigma": y.sigma, "yaw_applied": ky,
                "yaw_steps": y.accepted, "yaw_outliers": y.outliers, "yaw_variance_factor": y.factor, "yaw_degenerate": y.degenerate, "yaw_confident_since_s": y.confident_since}


def scale_increment(delta, cov, kt: float, vt: float, ky: float = 1.0, vy: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Wheel increment (dx m, dy m, dyaw rad; frame of its start) and covariance (3 x 3) with the
    translation scale ``kt`` (variance ``vt``) and yaw scale ``ky`` (variance ``vy``) applied:
    ``J delta`` and ``J cov J^T`` plus the scales' own variance, J = diag(k_t, k_t, k_yaw). Exact for
    an increment composed of many steps as far as ``kt`` goes (the steps' rotations do not change)."""
    d = np.asarray(delta, dtype=np.float64)
    c = np.asarray(cov, dtype=np.float64)
    if kt == 1.0 and ky == 1.0:
        return d, c
    jac = np.array([kt, kt, ky])
    out = d * jac
    out_cov = c * np.outer(jac, jac)
    tr = np.array([d[0], d[1], 0.0])
    out_cov = out_cov + vt * np.outer(tr, tr)
    out_cov[2, 2] += vy * d[2] ** 2
    return out, out_cov
