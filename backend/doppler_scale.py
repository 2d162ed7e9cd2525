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
nonparametric maximum-likelihood estimate from a histogram of every inlier's ``e_m`` so far (EM, a few
warm-started iterations per scan). Each point's horizontal direction is then scaled by
``E[cos el | e_m] / cos(e_m)`` and (v, w) re-solved by least squares over the Doppler fit's inliers.
Angles in rad in each radar's mounting frame (elevation above its x-y plane); directions and lever
arms in ``base_link``.
"""

from __future__ import annotations

import numpy as np
from scipy.special import ndtr

from mmwave_slam.configs.robot import Robot
from mmwave_slam.frontend.doppler import DopplerFit, ego_design, unit_directions
from mmwave_slam.frontend.scan import MergedScan

# Numerical resolution of the deconvolution (not tunables): the grid and histogram are far finer than
# the ~3 deg elevation noise, and 3 warm-started EM iterations per scan (~13 scans/s) converge within
# the first seconds of driving (the weights change by < 1e-3 per scan after ~200 scans on the corridor).
_NODES = 27
_BINS = 52
_EM_ITERATIONS = 3


class ElevationPrior:
    """Distribution of the true elevation of one radar's returns over its window (rad), estimated
    from the measured elevations (see the module docstring)."""

    def __init__(self, window: tuple[float, float], sigma: float):
        lo, hi = float(window[0]), float(window[1])
        if not hi > lo or sigma <= 0:
            raise ValueError(f"elevation window {window} must be increasing and sigma {sigma} > 0")
        self.sigma = float(sigma)
        self.nodes = np.linspace(lo, hi, _NODES)
        self.edges = np.linspace(lo, hi, _BINS + 1)
        centres = 0.5 * (self.edges[1:] + self.edges[:-1])
        self._z = ndtr((hi - self.nodes) / sigma) - ndtr((lo - self.nodes) / sigma)   # P(kept | node)
        self._bin_lik = self._likelihood(centres)
        self.counts = np.zeros(_BINS)
        self.weights = np.full(_NODES, 1.0 / _NODES)     # mixing weights of the *observed* mixture

    def _likelihood(self, e_m: np.ndarray) -> np.ndarray:
        """(N, nodes) density of ``e_m`` given each node (truncated normal, up to a constant)."""
        return np.exp(-0.5 * np.square((e_m[:, None] - self.nodes[None, :]) / self.sigma)) / self._z

    def add(self, e_m: np.ndarray) -> None:
        """Add measured elevations (rad) to the histogram and refine the weights by EM."""
        e_m = np.asarray(e_m, dtype=np.float64)
        self.counts += np.histogram(e_m[np.isfinite(e_m)], self.edges)[0]
        total = self.counts.sum()
        if total == 0:
            return
        for _ in range(_EM_ITERATIONS):
            resp = self._bin_lik * self.weights
            resp /= np.maximum(resp.sum(axis=1, keepdims=True), 1e-300)
            self.weights = (self.counts @ resp) / total

    def expected_cos(self, e_m: np.ndarray) -> np.ndarray:
        """``E[cos el | e_m]`` (N,) under the current weights."""
        post = self._likelihood(np.asarray(e_m, dtype=np.float64)) * self.weights
        return (post @ np.cos(self.nodes)) / np.maximum(post.sum(axis=1), 1e-300)

    def true_distribution(self) -> np.ndarray:
        """Weights of the true elevations on ``nodes`` (sum 1): the observed ones over P(kept)."""
        p = self.weights / self._z
        return p / p.sum()


class DopplerSpeed:
    """Elevation-corrected (v, w) of ``base_link`` from merged scans of one robot; ``scan.radar``
    indexes ``robot.radars``. ``sigma``: the radars' elevation noise (rad)."""

    def __init__(self, robot: Robot, sigma: float):
        ext = [robot.extrinsic(r.name) for r in robot.radars]
        self.rotations = np.array([e[:3, :3] for e in ext]).reshape(-1, 3, 3)
        self.levers = np.array([e[:3, 3] for e in ext]).reshape(-1, 3)
        windows = [robot.radar_model(r.name).elevation_fov_rad for r in robot.radars]
        # a radar without an elevation window (2-D array, e0 == e1) measures no elevation: nothing to correct
        self.priors = [ElevationPrior(w, sigma) if w[1] > w[0] else None for w in windows]

    def speed(self, scan: MergedScan, fit: DopplerFit) -> np.ndarray | None:
        """(v m/s, w rad/s) re-solved over ``fit.inliers`` with the corrected directions; None when the
        fit was refused or fewer than 3 inliers have a direction."""
        if not fit.ok:
            return None
        dirs = unit_directions(scan.points - scan.origin)
        use = fit.inliers & np.isfinite(dirs).all(axis=1)
        if use.sum() < 3:
            return None
        dirs, radar = dirs[use], scan.radar[use]
        in_radar = np.einsum("nji,nj->ni", self.rotations[radar], dirs)      # R^T d per point
        e_m = np.arcsin(np.clip(in_radar[:, 2], -1.0, 1.0))
        scale = np.ones(len(e_m))
        for k in np.unique(radar):
            if self.priors[k] is None:
                continue
            sel = radar == k
            self.priors[k].add(e_m[sel])
            scale[sel] = self.priors[k].expected_cos(e_m[sel]) / np.maximum(np.cos(e_m[sel]), 1e-9)
        dirs[:, :2] *= scale[:, None]
        a = ego_design(dirs, self.levers[radar], lateral=len(fit.params) > 2)
        return np.linalg.lstsq(a, scan.doppler[use], rcond=None)[0][:2]
