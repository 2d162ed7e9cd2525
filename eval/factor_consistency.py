"""Are a run's factor covariances honest? NEES of every graph factor against the true poses.

``python -m mmwave_slam.eval.factor_consistency RUN_DIR [RUN_DIR ...]`` reads ``RUN_DIR/graph.g2o`` (each
factor's measurement and full information matrix, gtsam's Pose2 tangent: x, y in the frame of the later
pose, yaw), ``RUN_DIR/graph_factors.txt`` (the kind of each EDGE_SE2 and the time of each graph key,
written by ``mmwave-slam run``) and ``RUN_DIR/ground_truth.tum``. For each factor i -> j its *true*
error is gtsam's BetweenFactor error at the true poses, ``e = Logmap(z^-1 (T_i^-1 T_j))`` (m, m, rad),
and ``NEES = e^T I e``. A consistent Pose2 factor has NEES ~ chi2(3): mean 3, 95 % below 7.81. Per kind
it reports the count, the NEES mean and median, the share inside the 95 % chi2 bound and, per axis
(x, y, yaw), ``ratio = sqrt(mean((e / sigma)^2))`` (sigma = sqrt of the covariance's diagonal: > 1 is
overconfident) and ``bias = mean(e / sigma)``. ``--span N``: the same for chains of N consecutive wheel /
ICP factors composed with their propagated covariance (white errors stay at NEES ~ 3, a correlated one
such as a scale bias grows with N). docs/backend.md "Factor consistency" quotes its output.
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import gtsam
import numpy as np
from scipy.stats import chi2

from mmwave_slam.backend.g2o import EdgeArrays, G2oError, edge_arrays, read_g2o
from mmwave_slam.eval.trajectory import TrajectoryError, interpolate_poses, read_tum

FACTORS_NAME = "graph_factors.txt"
#: chi2 95 % bound of a 3-dof error (Pose2)
CHI2_95 = float(chi2.ppf(0.95, 3))
#: largest gap (s) between a key time and the ground-truth samples around it (the simulator writes 50 Hz)
MAX_GT_GAP = 0.1


@dataclass(frozen=True)
class FactorErrors:
    """One row per factor: ``kind``, true error ``e`` (N, 3: m, m, rad, gtsam tangent), stated ``cov``
    (N, 3, 3) and ``nees``; ``uncovered``: factors left out because the truth does not cover a key."""

    kind: np.ndarray
    e: np.ndarray
    cov: np.ndarray
    nees: np.ndarray
    uncovered: int


@dataclass(frozen=True)
class KindStats:
    """Consistency of one factor kind (see the module docstring)."""

    kind: str
    count: int
    nees_mean: float
    nees_median: float
    inside_95: float
    ratio: tuple[float, float, float]
    bias: tuple[float, float, float]


def read_factor_kinds(path: str | Path) -> tuple[dict[int, float], list[tuple[int, int, str]]]:
    """``graph_factors.txt`` -> (graph key -> time (s), [(i, j, kind)] in graph.g2o's edge order)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: not found (written by `mmwave-slam run` next to graph.g2o since the factor-kind export)")
    times, edges = {}, []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        try:
            if tok[0] == "VERTEX" and len(tok) == 3:
                times[int(tok[1])] = float(tok[2])
                continue
            if tok[0] == "EDGE" and len(tok) == 4:
                edges.append((int(tok[1]), int(tok[2]), tok[3]))
                continue
        except ValueError:
            pass
        raise ValueError(f"{path}:{number}: expected 'VERTEX key t' or 'EDGE i j kind', got '{line.strip()}'")
    return times, edges


@dataclass(frozen=True)
class RunFactors:
    """A run's graph factors next to the truth: ``edges`` (graph.g2o), ``kind`` per edge, ``true`` pose
    (N keys, 3: x, y, yaw in the reference frame) of each of ``edges.keys`` and ``covered`` (the truth
    spans the key's time)."""

    edges: EdgeArrays
    kind: np.ndarray
    true: np.ndarray
    covered: np.ndarray


def load_factors(g2o_path: str | Path, kinds: list[tuple[int, int, str]], key_t: dict[int, float],
                 gt_t: np.ndarray, gt: np.ndarray) -> RunFactors:
    """Pair every EDGE_SE2 of ``g2o_path`` with its kind (``kinds`` in its order) and the true poses of
    its keys (``key_t``: time (s) of each key; ``gt_t`` / ``gt``: the truth, s and (N, 3))."""
    graph, _ = read_g2o(g2o_path)
    edges = edge_arrays(graph)
    ki, kj = edges.keys[edges.i], edges.keys[edges.j]
    if len(kinds) != len(ki) or any((a, b) != (int(x), int(y)) for (a, b, _), x, y in zip(kinds, ki, kj)):
        raise ValueError(f"{g2o_path}: its {len(ki)} edges do not match the {len(kinds)} rows of the factor-kind file")
    missing = sorted(set(edges.keys.tolist()) - set(key_t))
    if missing:
        raise ValueError(f"{g2o_path}: no time for {len(missing)} graph keys (e.g. {missing[0]})")
    true, gap = interpolate_poses(gt_t, gt, np.array([key_t[int(k)] for k in edges.keys]))
    return RunFactors(edges, np.array([k for _, _, k in kinds], dtype=object), true, gap <= MAX_GT_GAP)


def _errors(kind, z, cov, true_i, true_j, uncovered: int) -> FactorErrors:
    """gtsam's BetweenFactorPose2 error at the true poses and its NEES under ``cov``."""
    e = np.array([gtsam.Pose2.Logmap(zk.between(gtsam.Pose2(*a).between(gtsam.Pose2(*b))))
                  for zk, a, b in zip(z, true_i, true_j)]).reshape(-1, 3)
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(cov), e)
    return FactorErrors(np.asarray(kind, dtype=object), e, np.asarray(cov).reshape(-1, 3, 3), nees, uncovered)


def factor_errors(run: RunFactors) -> FactorErrors:
    """True error, stated covariance and NEES of every factor whose two keys the truth covers."""
    ed = run.edges
    ok = run.covered[ed.i] & run.covered[ed.j]
    z = [gtsam.Pose2(*row) for row in ed.z[ok]]
    return _errors(run.kind[ok], z, np.linalg.inv(ed.info[ok]), run.true[ed.i[ok]], run.true[ed.j[ok]],
                   int((~ok).sum()))


def chain_errors(run: RunFactors, kind: str, span: int) -> FactorErrors:
    """The same for chains of ``span`` consecutive factors k -> k + 1 of one ``kind`` (windows every
    ``span // 2`` keys), composed with the first-order covariance ``C = Ad(z_k^-1) C Ad(z_k^-1)^T + C_k``.
    White per-step errors keep NEES ~ 3 at any span; a correlated error (a scale bias) makes it grow."""
    ed = run.edges
    step = np.flatnonzero((run.kind == kind) & (ed.keys[ed.j] == ed.keys[ed.i] + 1))
    by_start = {int(ed.i[e]): int(e) for e in step}
    zs, covs, firsts, lasts = [], [], [], []
    for start in range(0, ed.keys.size, max(1, span // 2)):
        chain = [by_start.get(start + q) for q in range(span)]
        if None in chain or not (run.covered[start] and run.covered[ed.j[chain[-1]]]):
            continue
        z, cov = gtsam.Pose2(*ed.z[chain[0]]), np.linalg.inv(ed.info[chain[0]])
        for e in chain[1:]:
            zk = gtsam.Pose2(*ed.z[e])
            adj = zk.inverse().AdjointMap()
            z, cov = z.compose(zk), adj @ cov @ adj.T + np.linalg.inv(ed.info[e])
        zs.append(z)
        covs.append(cov)
        firsts.append(start)
        lasts.append(int(ed.j[chain[-1]]))
    return _errors([f"{kind} x{span}"] * len(zs), zs, np.array(covs).reshape(-1, 3, 3), run.true[firsts],
                   run.true[lasts], 0)


def kind_stats(err: FactorErrors) -> list[KindStats]:
    """Per kind (in order of first appearance) the statistics of the module docstring."""
    out = []
    for kind in dict.fromkeys(err.kind.tolist()):
        m = err.kind == kind
        sigma = np.sqrt(np.diagonal(err.cov[m], axis1=1, axis2=2))
        z = err.e[m] / sigma
        out.append(KindStats(kind, int(m.sum()), float(err.nees[m].mean()), float(np.median(err.nees[m])),
                             float((err.nees[m] <= CHI2_95).mean()), tuple(np.sqrt((z**2).mean(axis=0)).tolist()),
                             tuple(z.mean(axis=0).tolist())))
    return out


def run_consistency(run_dir: str | Path, spans: tuple[int, ...] = ()) -> tuple[list[KindStats], int]:
    """:func:`kind_stats` of a run folder (graph.g2o, graph_factors.txt, ground_truth.tum), then those of
    the wheel and ICP chains of each of ``spans`` factors, and the number of factors the truth did not cover."""
    run = Path(run_dir)
    key_t, kinds = read_factor_kinds(run / FACTORS_NAME)
    gt_t, gt = read_tum(run / "ground_truth.tum")
    data = load_factors(run / "graph.g2o", kinds, key_t, gt_t, gt)
    err = factor_errors(data)
    if not len(err.nees):
        spacing = float(np.median(np.diff(gt_t))) if len(gt_t) > 1 else float("inf")
        raise ValueError(f"{run}: no factor has both keys within {MAX_GT_GAP} s of ground-truth samples (median "
                         f"spacing {spacing:.3g} s; a sparse reference such as a CARMEN gfs log is no per-factor truth)")
    stats = kind_stats(err)
    for kind in ("wheel", "icp", "odometry"):
        for span in spans:
            chains = chain_errors(data, kind, span)
            if len(chains.nees):
                stats += kind_stats(chains)
    return stats, err.uncovered


def format_stats(name: str, stats: list[KindStats], uncovered: int) -> list[str]:
    """Text table of :func:`kind_stats` (one line per kind)."""
    lines = [f"{name}: factor NEES against ground truth (consistent Pose2: mean 3, 95 % inside {CHI2_95:.2f})"
             + (f"; {uncovered} factors outside the truth left out" if uncovered else ""),
             f"{'kind':<10} {'count':>5} {'NEES mean':>9} {'median':>7} {'in 95%':>6}   "
             f"{'err/sigma RMS x, y, yaw':<24} {'bias (mean err/sigma) x, y, yaw'}"]
    for s in stats:
        lines.append(f"{s.kind:<10} {s.count:>5} {s.nees_mean:>9.2f} {s.nees_median:>7.2f} {s.inside_95:>6.2f}   "
                     + f"{s.ratio[0]:>6.2f} {s.ratio[1]:>6.2f} {s.ratio[2]:>6.2f}      "
                     + f"{s.bias[0]:>+6.2f} {s.bias[1]:>+6.2f} {s.bias[2]:>+6.2f}")
    return lines


def main(argv: list[str] | None = None) -> int:
    """``python -m mmwave_slam.eval.factor_consistency RUN_DIR...``: print the table of each run."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m mmwave_slam.eval.factor_consistency",
                                     description="NEES of a run's graph factors against its ground truth, per factor kind.")
    parser.add_argument("runs", nargs="+", help="run folders (graph.g2o + graph_factors.txt + ground_truth.tum)")
    parser.add_argument("--span", type=int, nargs="*", default=[10, 40], metavar="N",
                        help="also chains of N consecutive wheel / ICP factors (default %(default)s keyframes)")
    parser.add_argument("--json", metavar="PATH", help="also write every run's statistics to PATH")
    args = parser.parse_args(argv)
    report = {}
    for run in args.runs:
        try:
            stats, uncovered = run_consistency(run, tuple(args.span))
        except (G2oError, TrajectoryError, ValueError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print("\n".join(format_stats(run, stats, uncovered)))
        report[run] = {"uncovered": uncovered, "kinds": [asdict(s) for s in stats]}
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
