"""Are a run's factor covariances honest? NEES of every graph factor against the true poses.

``python -m mmwave_slam.eval.factor_consistency RUN_DIR [RUN_DIR ...]`` reads ``RUN_DIR/graph.g2o`` (each
factor's measurement and full information matrix, gtsam's Pose2 tangent: x, y in the frame of the later
pose, yaw), ``RUN_DIR/graph_factors.txt`` (the kind of each EDGE_SE2 and the time of each graph key,
written by ``mmwave-slam run``) and ``RUN_DIR/ground_truth.tum``. For each factor i -> j its *true*
error is gtsam's BetweenFactor error at the true poses, ``e = Logmap(z^-1 (T_i^-1 T_j))`` (m, m, rad),
and ``NEES = e^T I e``. A consistent Pose2 factor has NEES ~ chi2(3): mean 3, 95 % below 7.81. Per kind
it reports the count, the NEES mean and median, the share inside the 95 % chi2 bound and, per axis
(x, y, yaw), ``ratio = sqrt(mean((e / sigma)^2))`` (sigma = sqrt of the covariance's diagonal: > 1 is
overconfident) and ``bias = mean(e / sigma)``. docs/backend.md "Factor consistency" quotes its output.
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import gtsam
import numpy as np
from scipy.stats import chi2

from mmwave_slam.backend.g2o import G2oError, edge_arrays, read_g2o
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


def factor_errors(g2o_path: str | Path, kinds: list[tuple[int, int, str]], key_t: dict[int, float],
                  gt_t: np.ndarray, gt: np.ndarray) -> FactorErrors:
    """True error, stated covariance and NEES of every EDGE_SE2 of ``g2o_path`` (``kinds`` in its order,
    ``key_t`` the time of each key, ``gt_t`` / ``gt`` the true poses (s; N, 3))."""
    graph, _ = read_g2o(g2o_path)
    edges = edge_arrays(graph)
    ki, kj = edges.keys[edges.i], edges.keys[edges.j]
    if len(kinds) != len(ki) or any((a, b) != (int(x), int(y)) for (a, b, _), x, y in zip(kinds, ki, kj)):
        raise ValueError(f"{g2o_path}: its {len(ki)} edges do not match the {len(kinds)} rows of the factor-kind file")
    missing = sorted(set(edges.keys.tolist()) - set(key_t))
    if missing:
        raise ValueError(f"{g2o_path}: no time for {len(missing)} graph keys (e.g. {missing[0]})")
    t_key = np.array([key_t[int(k)] for k in edges.keys])
    true, gap = interpolate_poses(gt_t, gt, t_key)
    covered = gap[edges.i] <= MAX_GT_GAP
    covered &= gap[edges.j] <= MAX_GT_GAP
    e = np.array([gtsam.Pose2.Logmap(gtsam.Pose2(*z).between(gtsam.Pose2(*true[a]).between(gtsam.Pose2(*true[b]))))
                  for z, a, b in zip(edges.z[covered], edges.i[covered], edges.j[covered])]).reshape(-1, 3)
    info = edges.info[covered]
    nees = np.einsum("ni,nij,nj->n", e, info, e)
    kind = np.array([k for (_, _, k), c in zip(kinds, covered) if c], dtype=object)
    return FactorErrors(kind, e, np.linalg.inv(info), nees, int((~covered).sum()))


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


def run_consistency(run_dir: str | Path) -> tuple[list[KindStats], int]:
    """:func:`kind_stats` of a run folder (graph.g2o, graph_factors.txt, ground_truth.tum) and the
    number of factors the truth did not cover."""
    run = Path(run_dir)
    key_t, kinds = read_factor_kinds(run / FACTORS_NAME)
    gt_t, gt = read_tum(run / "ground_truth.tum")
    err = factor_errors(run / "graph.g2o", kinds, key_t, gt_t, gt)
    return kind_stats(err), err.uncovered


def format_stats(name: str, stats: list[KindStats], uncovered: int) -> list[str]:
    """Text table of :func:`kind_stats` (one line per kind)."""
    lines = [f"{name}: factor NEES against ground truth (consistent Pose2: mean 3, 95 % inside {CHI2_95:.2f})"
             + (f"; {uncovered} factors outside the truth left out" if uncovered else ""),
             f"{'kind':<9} {'count':>5} {'NEES mean':>9} {'median':>7} {'in 95%':>6}   "
             f"{'err/sigma RMS x, y, yaw':<24} {'bias (mean err/sigma) x, y, yaw'}"]
    for s in stats:
        lines.append(f"{s.kind:<9} {s.count:>5} {s.nees_mean:>9.2f} {s.nees_median:>7.2f} {s.inside_95:>6.2f}   "
                     + f"{s.ratio[0]:>6.2f} {s.ratio[1]:>6.2f} {s.ratio[2]:>6.2f}      "
                     + f"{s.bias[0]:>+6.2f} {s.bias[1]:>+6.2f} {s.bias[2]:>+6.2f}")
    return lines


def main(argv: list[str] | None = None) -> int:
    """``python -m mmwave_slam.eval.factor_consistency RUN_DIR...``: print the table of each run."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m mmwave_slam.eval.factor_consistency",
                                     description="NEES of a run's graph factors against its ground truth, per factor kind.")
    parser.add_argument("runs", nargs="+", help="run folders (graph.g2o + graph_factors.txt + ground_truth.tum)")
    parser.add_argument("--json", metavar="PATH", help="also write every run's statistics to PATH")
    args = parser.parse_args(argv)
    report = {}
    for run in args.runs:
        try:
            stats, uncovered = run_consistency(run)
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
