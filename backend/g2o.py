"""2-D pose graphs in the g2o text format (VERTEX_SE2 / EDGE_SE2) and the SE-Sync cost.

``EDGE_SE2 i j dx dy dyaw I11 I12 I13 I22 I23 I33``: the measured pose of ``j`` in the frame
of ``i`` (m, m, rad) and the upper triangle of its information matrix (ordered x, y, yaw, the
same order as gtsam's Pose2 tangent). Reading goes through ``gtsam.readG2o(path, False)``,
which keeps the full information matrix (checked in the tests) and, for a vertex the file
does not list, composes the first edge that reaches it (what CSAIL.g2o relies on).
Writing uses 17 significant digits: ``gtsam.writeG2o`` rounds to 6 (measured: 3533.219465 is
written 3533.22) and refuses robust noise models.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, minimum_spanning_tree

_FIELDS = {"VERTEX_SE2": 5, "EDGE_SE2": 12}


class G2oError(ValueError):
    """A g2o file is missing, malformed or not a connected 2-D pose graph."""


@dataclass(frozen=True)
class EdgeArrays:
    """The relative-pose factors of a graph as arrays (one row per edge).

    ``i``, ``j``: row indices into ``keys``; ``z``: measured (dx, dy, dyaw) of j in i's frame;
    ``info``: 3 x 3 information matrices (x, y, yaw); ``factor``: index in the gtsam graph.
    """

    keys: np.ndarray
    i: np.ndarray
    j: np.ndarray
    z: np.ndarray
    info: np.ndarray
    factor: np.ndarray

    @property
    def kappa(self) -> np.ndarray:
        """SE-Sync rotational precision of each edge (2-D: the yaw information I33)."""
        return self.info[:, 2, 2]

    @property
    def tau(self) -> np.ndarray:
        """SE-Sync translational precision: 2 / trace(inverse of the 2 x 2 translation information)."""
        return 2.0 / np.trace(np.linalg.inv(self.info[:, :2, :2]), axis1=1, axis2=2)


def gaussian_part(model):
    """The Gaussian part of a (possibly robust) gtsam noise model."""
    return model.noise() if isinstance(model, gtsam.noiseModel.Robust) else model


def _check_file(path: Path) -> tuple[int, int]:
    """Validate records before gtsam sees them (its errors carry no line number)."""
    if not path.is_file():
        raise G2oError(f"{path}: file not found")
    n_vertices = n_edges = 0
    with path.open() as handle:
        for number, line in enumerate(handle, 1):
            tokens = line.split()
            if not tokens or tokens[0].startswith("#"):
                continue
            tag = tokens[0]
            if tag not in _FIELDS:
                raise G2oError(f"{path}:{number}: unsupported record '{tag}' (only VERTEX_SE2 and EDGE_SE2)")
            if len(tokens) != _FIELDS[tag]:
                raise G2oError(f"{path}:{number}: {tag} needs {_FIELDS[tag] - 1} fields, got {len(tokens) - 1}")
            try:
                ids = [int(tok) for tok in tokens[1:3 if tag == "EDGE_SE2" else 2]]
                values = np.array(tokens[len(ids) + 1:], dtype=np.float64)
            except ValueError:
                raise G2oError(f"{path}:{number}: not a number in '{line.strip()}'") from None
            if min(ids) < 0 or not np.all(np.isfinite(values)):
                raise G2oError(f"{path}:{number}: negative id or non-finite value in '{line.strip()}'")
            if tag == "EDGE_SE2":
                a, b, c, d, e, f = values[3:]
                info = np.array([[a, b, c], [b, d, e], [c, e, f]])
                if ids[0] == ids[1] or np.linalg.eigvalsh(info)[0] <= 0:
                    raise G2oError(f"{path}:{number}: self-loop or information matrix not positive definite")
                n_edges += 1
            else:
                n_vertices += 1
    if n_edges == 0:
        raise G2oError(f"{path}: no EDGE_SE2 records")
    return n_vertices, n_edges


def read_g2o(path: str | Path) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """Read a 2-D g2o file -> (graph of BetweenFactorPose2, initial Values); raises G2oError."""
    path = Path(path)
    _, n_edges = _check_file(path)
    try:
        graph, initial = gtsam.readG2o(str(path), False)
    except (RuntimeError, ValueError) as exc:
        raise G2oError(f"{path}: gtsam.readG2o failed: {exc}") from None
    if graph.size() != n_edges:
        raise G2oError(f"{path}: gtsam read {graph.size()} edges, the file has {n_edges}")
    edges = edge_arrays(graph)
    missing = set(edges.keys.tolist()) - set(initial.keys())
    if missing:
        raise G2oError(f"{path}: no initial pose for {len(missing)} vertices (e.g. {min(missing)})")
    return graph, initial


def write_g2o(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, path: str | Path) -> None:
    """Write the poses and the Gaussian part of every BetweenFactorPose2 (17 significant digits); a
    graph of one pose (a run that ended at its first keyframe) is written as its vertex alone."""
    edges = edge_arrays(graph, allow_empty=True)
    lines = []
    for key in sorted(values.keys()):
        p = values.atPose2(key)
        lines.append(f"VERTEX_SE2 {key} {p.x():.17g} {p.y():.17g} {p.theta():.17g}")
    upper = edges.info[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]
    for a, b, z, u in zip(edges.keys[edges.i], edges.keys[edges.j], edges.z, upper):
        numbers = " ".join(f"{x:.17g}" for x in (*z, *u))
        lines.append(f"EDGE_SE2 {a} {b} {numbers}")
    Path(path).write_text("\n".join(lines) + "\n")


def edge_arrays(graph: gtsam.NonlinearFactorGraph, allow_empty: bool = False) -> EdgeArrays:
    """Collect the graph's BetweenFactorPose2 factors (other factors are skipped) as arrays; a graph
    without any is a G2oError unless ``allow_empty`` (then the arrays are empty)."""
    pairs, z, info, index = [], [], [], []
    for k in range(graph.size()):
        factor = graph.at(k)
        if not isinstance(factor, gtsam.BetweenFactorPose2):
            continue
        a, b = factor.keys()
        m = factor.measured()
        pairs.append((a, b))
        z.append((m.x(), m.y(), m.theta()))
        info.append(gaussian_part(factor.noiseModel()).information())
        index.append(k)
    if not pairs and not allow_empty:
        raise G2oError("the graph has no BetweenFactorPose2 factors")
    pairs_arr = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    keys, inverse = np.unique(pairs_arr, return_inverse=True)
    inverse = inverse.reshape(-1, 2)
    return EdgeArrays(keys, inverse[:, 0], inverse[:, 1], np.array(z).reshape(-1, 3), np.array(info).reshape(-1, 3, 3),
                      np.array(index, dtype=np.int64))


def poses_array(values: gtsam.Values, keys: np.ndarray) -> np.ndarray:
    """(x, y, yaw) rows of the Pose2 values at ``keys``."""
    return np.array([[p.x(), p.y(), p.theta()] for p in (values.atPose2(int(k)) for k in keys)])


def spanning_tree_initial(graph: gtsam.NonlinearFactorGraph) -> gtsam.Values:
    """Initial poses by composing measurements along a spanning tree from the smallest key.

    The tree is the minimum spanning tree with edge weight |key_j - key_i|, so the odometry
    chain (consecutive keys) is preferred and loop closures only bridge gaps. The root is the
    identity. Raises G2oError if the graph is not connected.
    """
    edges = edge_arrays(graph)
    n = edges.keys.size
    lo, hi = np.minimum(edges.i, edges.j), np.maximum(edges.i, edges.j)
    _, first = np.unique(lo * n + hi, return_index=True)  # one edge per vertex pair
    weight = np.abs(edges.keys[edges.j[first]] - edges.keys[edges.i[first]]).astype(np.float64)
    tree = minimum_spanning_tree(coo_matrix((weight, (lo[first], hi[first])), shape=(n, n)).tocsr())
    order, parent = breadth_first_order(tree, 0, directed=False, return_predecessors=True)
    if order.size != n:
        raise G2oError(f"the graph is not connected: {n - order.size} of {n} poses unreachable from key {edges.keys[0]}")
    edge_of = {(int(edges.i[e]), int(edges.j[e])): int(e) for e in first}
    poses = {0: gtsam.Pose2()}
    for node in order[1:]:
        p = int(parent[node])
        if (p, int(node)) in edge_of:
            z = edges.z[edge_of[(p, int(node))]]
            poses[int(node)] = poses[p].compose(gtsam.Pose2(*z))
        else:
            z = edges.z[edge_of[(int(node), p)]]
            poses[int(node)] = poses[p].compose(gtsam.Pose2(*z).inverse())
    values = gtsam.Values()
    for idx, pose in poses.items():
        values.insert(int(edges.keys[idx]), pose)
    return values


def _sesync_residuals(x: np.ndarray, edges: EdgeArrays) -> np.ndarray:
    """4 residuals per edge whose squared sum is the SE-Sync objective (x = poses row-major)."""
    p = x.reshape(-1, 3)
    pi, pj = p[edges.i], p[edges.j]
    phi = pi[:, 2] + edges.z[:, 2]
    rk = np.sqrt(2.0 * edges.kappa)
    rt = np.sqrt(edges.tau)
    c, s = np.cos(pi[:, 2]), np.sin(pi[:, 2])
    tx = pj[:, 0] - pi[:, 0] - (c * edges.z[:, 0] - s * edges.z[:, 1])
    ty = pj[:, 1] - pi[:, 1] - (s * edges.z[:, 0] + c * edges.z[:, 1])
    return np.stack([rk * (np.cos(pj[:, 2]) - np.cos(phi)), rk * (np.sin(pj[:, 2]) - np.sin(phi)),
                     rt * tx, rt * ty], axis=1).ravel()


def sesync_cost(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> float:
    """The SE-Sync objective (Rosen et al. 2019, problem 1) of ``values``:

    sum over edges of kappa ||R_j - R_i R_ij||_F^2 + tau ||t_j - t_i - R_i t_ij||^2, with kappa
    and tau from each edge's information as SE-Sync's ``read_g2o_file`` sets them in 2-D
    (kappa = I33, tau = 2 / trace(inv([[I11, I12], [I12, I22]]))). No factor 1/2.
    """
    edges = edge_arrays(graph)
    r = _sesync_residuals(poses_array(values, edges.keys).ravel(), edges)
    return float(r @ r)


def _sesync_jacobian(x: np.ndarray, edges: EdgeArrays):
    """Sparse Jacobian (4 m x 3 n, CSC) of :func:`_sesync_residuals` at poses ``x``."""
    p = x.reshape(-1, 3)
    m = edges.i.size
    ti, tj = p[edges.i, 2], p[edges.j, 2]
    phi = ti + edges.z[:, 2]
    rk, rt = np.sqrt(2.0 * edges.kappa), np.sqrt(edges.tau)
    c, s = np.cos(ti), np.sin(ti)
    dtx = s * edges.z[:, 0] + c * edges.z[:, 1]  # d tx / d theta_i
    dty = -(c * edges.z[:, 0] - s * edges.z[:, 1])  # d ty / d theta_i
    row = 4 * np.arange(m)[:, None] + np.array([0, 0, 1, 1, 2, 2, 2, 3, 3, 3])
    col = np.stack([3 * edges.j + 2, 3 * edges.i + 2, 3 * edges.j + 2, 3 * edges.i + 2,
                    3 * edges.j, 3 * edges.i, 3 * edges.i + 2,
                    3 * edges.j + 1, 3 * edges.i + 1, 3 * edges.i + 2], axis=1)
    val = np.stack([-rk * np.sin(tj), rk * np.sin(phi), rk * np.cos(tj), -rk * np.cos(phi),
                    rt, -rt, rt * dtx, rt, -rt, rt * dty], axis=1)
    return coo_matrix((val.ravel(), (row.ravel(), col.ravel())), shape=(4 * m, x.size)).tocsc()


def sesync_minimize(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int = 50,
                    rtol: float = 1e-12) -> tuple[float, gtsam.Values]:
    """Locally minimize the SE-Sync objective from ``values`` (damped Gauss-Newton, first pose fixed).

    A check against SE-Sync's published optima: its certified global minimum equals this local
    one when ``values`` is in its basin (for example gtsam's chi2 optimum). Stops when the cost
    decreases by less than ``rtol`` (relative) or after ``max_iterations``. Returns (cost, poses).
    """
    from scipy.sparse import identity
    from scipy.sparse.linalg import spsolve

    edges = edge_arrays(graph)
    x = poses_array(values, edges.keys).ravel()
    r = _sesync_residuals(x, edges)
    cost, damping = float(r @ r), 0.0
    for _ in range(max_iterations):
        jac = _sesync_jacobian(x, edges)[:, 3:]  # the first pose is the gauge
        normal, grad = (jac.T @ jac).tocsc(), jac.T @ r
        while True:
            step = spsolve(normal + damping * identity(normal.shape[0], format="csc"), -grad)
            trial = x.copy()
            trial[3:] += step
            r_trial = _sesync_residuals(trial, edges)
            trial_cost = float(r_trial @ r_trial)
            if trial_cost <= cost:
                damping /= 10.0
                break
            damping = max(10.0 * damping, 1e-6 * normal.diagonal().max())
            if damping > 1e12 * normal.diagonal().max():
                trial, r_trial, trial_cost = x, r, cost
                break
        decrease = cost - trial_cost
        x, r, cost = trial, r_trial, trial_cost
        if decrease <= rtol * cost:
            break
    out = gtsam.Values()
    for key, (px, py, yaw) in zip(edges.keys, x.reshape(-1, 3)):
        out.insert(int(key), gtsam.Pose2(px, py, yaw))
    return cost, out
