"""Node-pair algebra of the reduced pose graph (backend/reduced_graph.py): inverting and fusing
increments with their covariances, composing poses with offsets, and :class:`PairFactors`, the table
of the one factor kept per node pair. Increments are (x m, y m, yaw rad) of pose j in the frame of
pose i with a 3 x 3 covariance in that frame (the convention of ``PoseGraph.add_between``).
"""

from __future__ import annotations

from array import array

import gtsam
import numpy as np

from mmwave_slam.backend.graph import pose2
from mmwave_slam.backend.kinematics import tangent_covariance, wrap_angle


def invert(delta, cov) -> tuple[np.ndarray, np.ndarray]:
    """Pose j in frame i (``delta``, covariance in frame i) -> pose i in frame j, covariance in frame j."""
    x, y, th = (float(v) for v in delta)
    c, s = np.cos(th), np.sin(th)
    inv = np.array([-c * x - s * y, s * x - c * y, -th])
    jac = np.array([[-c, -s, inv[1]], [s, -c, -inv[0]], [0.0, 0.0, -1.0]])
    return inv, jac @ np.asarray(cov) @ jac.T


def fuse(z1, c1, z2, c2) -> tuple[np.ndarray, np.ndarray, float]:
    """Information-weighted fusion of two measurements of the same increment (covariances in the
    frame of its start): the fused increment, its covariance, and the chi2 (3 dof) between the two.
    Done in gtsam's tangent at ``z1`` (``z = z1 * Expmap(xi)``)."""
    t1, t2 = tangent_covariance(z1, c1), tangent_covariance(z2, c2)
    xi = np.asarray(gtsam.Pose2.Logmap(pose2(z1).between(pose2(z2))))
    i1, i2 = np.linalg.inv(t1), np.linalg.inv(t2)
    cf = np.linalg.inv(i1 + i2)
    zf = pose2(z1).compose(gtsam.Pose2.Expmap(cf @ i2 @ xi))
    out = np.array([zf.x(), zf.y(), zf.theta()])
    chi2 = float(xi @ np.linalg.solve(t1 + t2, xi))
    cf = 0.5 * (cf + cf.T)
    return out, tangent_covariance([0.0, 0.0, -out[2]], cf), chi2


def compose_many(poses: np.ndarray, deltas: np.ndarray) -> np.ndarray:
    """Poses (N, 3) each moved by its delta (N, 3, in the pose's frame); yaw wrapped."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    return np.column_stack([poses[:, 0] + c * deltas[:, 0] - s * deltas[:, 1],
                            poses[:, 1] + s * deltas[:, 0] + c * deltas[:, 1],
                            wrap_angle(poses[:, 2] + deltas[:, 2])])


class PairFactors:
    """Node pair (i, j), i < j < 2**32 -> (factor id, increment z (x, y, yaw) from i to j, its 3 x 3
    covariance in i's frame) of the pair's one factor (of the kind the table is kept for): 13 float64
    per pair in one array (~0.2 kB a pair where a tuple of two arrays took ~0.5 kB); values read back
    are the ones stored."""

    WIDTH = 13

    def __init__(self):
        self._slot: dict[int, int] = {}
        self._rows = array("d")

    def __len__(self) -> int:
        return len(self._slot)

    def get(self, i: int, j: int) -> tuple[int, np.ndarray, np.ndarray] | None:
        slot = self._slot.get(i << 32 | j)
        if slot is None:
            return None
        row = np.asarray(self._rows[self.WIDTH * slot: self.WIDTH * (slot + 1)])
        return int(row[0]), row[1:4], row[4:].reshape(3, 3)

    def put(self, i: int, j: int, fid: int, z, cov) -> None:
        """Set (or replace) the pair's factor id, increment and covariance."""
        if not 0 <= i < j < 2 ** 32:
            raise ValueError(f"pair ({i}, {j}): need 0 <= i < j < 2**32")
        row = [float(fid), *np.asarray(z, dtype=np.float64).ravel(), *np.asarray(cov, dtype=np.float64).ravel()]
        if len(row) != self.WIDTH:
            raise ValueError(f"pair ({i}, {j}): z must have 3 values and cov 3 x 3")
        slot = self._slot.setdefault(i << 32 | j, len(self._slot))
        if slot == len(self._rows) // self.WIDTH:
            self._rows.extend(row)
        else:
            self._rows[self.WIDTH * slot: self.WIDTH * (slot + 1)] = array("d", row)
