"""Re-express the wheel factors of the keyframes before the wheel translation scale was settled.

The online calibration (``backend/calibration.py``) applies the wheel translation scale k_t once it
is confident (1-sigma 0.3 %, ~20-25 s into the thesis corridor runs), and its estimate keeps moving
afterwards (1.0048 at 24 s -> 1.0065 at the end of one run; true 1.008). The keyframes before that
entered the graph on wheel factors at k_t = 1 (0.8 % short on the simulated robot) or at an early
estimate, and that first stretch is the map's first pass: later passes are tied to it by loops.
So until the scale has *settled* (1-sigma <= ``SETTLED_SIGMA``) every wheel factor is remembered with
its uncalibrated increment; whenever the applied k_t has moved by more than ``STEP`` from the one a
remembered factor was built with, that factor is removed from iSAM2 and added again with the new
k_t (and its variance), in one extra update; once settled, a last re-expression and the memory is
freed (docs/backend.md "Wheel calibration"); also when the reduced graph takes over the full graph first. Only the translation scale: the yaw scale, estimated
from ICP turns that over-rotate, is biased (+0.3..0.9 %) and applying the true one from the start
did not help (same section).

Which scale a keyframe's increment was calibrated with travels with the data
(:attr:`Candidate.wheel_scale` -> :attr:`KeyframeInput.wheel_scale`), so inline, worker and
``reoptimize`` runs do the same.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mmwave_slam.backend.calibration import scale_increment
from mmwave_slam.backend.graph import GraphUpdateError, PoseGraph

#: 1-sigma of k_t below which the scale counts as settled (half the calibration's confident_sigma 0.003)
SETTLED_SIGMA = 0.0015
#: change of the applied k_t that re-expresses the remembered factors (0.1 % = 1 cm over 10 m)
STEP = 0.001
#: wheel factors remembered at most (a robot whose scale never settles, e.g. one without Doppler, stops
#: after this many keyframes: ~7 minutes of 0.2 m keyframes at 0.5 m/s)
MAX_PENDING = 4096


@dataclass
class _Remembered:
    factor: int
    i: int
    j: int
    delta: np.ndarray        # uncalibrated increment (frame of pose i)
    covariance: np.ndarray   # its covariance, before the graph's floor
    scale: float             # the k_t the factor in the graph was built with


@dataclass
class WheelRecalibration:
    """Wheel factors re-added as the wheel translation scale settles (see the module doc)."""

    graph: PoseGraph
    enabled: bool = True
    remembered: list[_Remembered] = field(default_factory=list)
    recalibrated: int = 0        # wheel factors re-added, summed over the re-expressions
    updates: int = 0             # re-expressions (extra iSAM2 updates)
    settled_scale: float | None = None   # the k_t of the last re-expression, once settled
    given_up: str = ""           # why the remembering stopped early, if so

    @property
    def active(self) -> bool:
        return self.enabled and not self.given_up and self.settled_scale is None

    def added(self, factor: int, i: int, j: int, delta, covariance, scale: tuple[float, float] | None) -> None:
        """Remember the wheel factor ``factor`` (pose i -> j, its increment and covariance before the
        graph's floor) of a keyframe calibrated with ``scale`` = (k_t, var k_t); None (not known) is not
        remembered."""
        if not self.active or scale is None:
            return
        if len(self.remembered) >= MAX_PENDING:
            self.remembered = []
            self.given_up = f"the wheel scale had not settled after {MAX_PENDING} keyframes"
            return
        kt = float(scale[0])
        jac = np.array([kt, kt, 1.0])
        self.remembered.append(_Remembered(int(factor), int(i), int(j), np.asarray(delta, dtype=np.float64) / jac,
                                           np.asarray(covariance, dtype=np.float64) / np.outer(jac, jac), kt))

    def on_keyframe(self, scale: tuple[float, float] | None) -> int:
        """After a keyframe calibrated with ``scale`` (k_t, var k_t): re-add the remembered factors built
        with a k_t more than ``STEP`` away (every one that differs, once settled). Returns how many."""
        if not self.active or scale is None or not self.remembered:
            return 0
        kt, vt = float(scale[0]), float(scale[1])
        settled = vt > 0.0 and math.sqrt(vt) <= SETTLED_SIGMA
        due = [r for r in self.remembered if (r.scale != kt if settled else abs(r.scale - kt) > STEP)]
        if due:
            try:
                for r in due:
                    self.graph.remove_factor(r.factor)
                    delta, cov = scale_increment(r.delta, r.covariance, kt, vt)
                    r.factor = self.graph.add_between(r.i, r.j, delta, cov, "wheel")
                self.graph.update()
            except (ValueError, GraphUpdateError) as exc:   # rolled back: the factors stay as they were
                self.graph.discard_pending()
                self.remembered, self.given_up = [], f"{type(exc).__name__}: {exc}"
                return 0
            for r in due:
                r.scale = kt
            self.recalibrated += len(due)
            self.updates += 1
        if settled:
            self.remembered, self.settled_scale = [], kt
        return len(due)

    def stop(self, reason: str) -> None:
        """Forget the remembered factors (the full graph was handed over: its factors are no longer
        the ones remembered); ``reason`` is reported unless the scale had settled already."""
        if self.active and self.remembered:
            self.given_up = reason
        self.remembered = []

    def report(self) -> dict:
        return {"recalibrated_wheel_factors": self.recalibrated, "recalibration_updates": self.updates,
                "settled_scale": self.settled_scale, "given_up": self.given_up or None}
