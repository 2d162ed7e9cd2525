"""How well does ICP measure the wheels' yaw scale? A finished run's candidate steps against its truth.

``python -m mmwave_slam.eval.scale_check RUN_DIR [RUN_DIR ...]`` reads ``RUN_DIR/frontend.npz`` (the
keyframe candidates: raw wheel odometry pose and ICP step, :mod:`~mmwave_slam.eval.frontend_cache`) and
``RUN_DIR/ground_truth.tum``. Over the candidate steps that turn by at least ``min_rotation`` (wheel yaw)
with an accepted ICP step it reports

* the wheels' true yaw scale ``k`` (truth = k x wheel, least squares through the origin),
* ICP yaw / true yaw (ratio of the sums, signed by the turn direction),
* the yaw scale an online estimator has by each of ``times`` from ICP vs wheel yaw - weighted by the
  stated ICP yaw variance (as :class:`~mmwave_slam.backend.calibration.WheelCalibration` weighs them,
  without its gate and prior) and unweighted - with the a posteriori 1-sigma and the error vs ``k``,
* the ICP yaw error per step (sd) next to the median stated sigma,
* with ``--turns``: the same yaw summed over each whole turn (:func:`turn_report`), the ICP's turn error
  and the k_yaw the turn sums give.

Times in s, yaw in rad, increments in the frame of the earlier candidate (docs/backend.md "Corridor
seeds 2 and 3" quotes its output).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mmwave_slam.eval.frontend_cache import CACHE_NAME, CacheError, load_frontend
from mmwave_slam.eval.trajectory import TrajectoryError, interpolate_poses, read_tum
from mmwave_slam.frontend.geometry import relative_pose

DEFAULT_TIMES = (50.0, 80.0, 100.0, float("inf"))


@dataclass(frozen=True)
class StepTable:
    """One row per candidate step k-1 -> k: end time ``t`` (s), raw ``wheel`` increment, ``truth``
    increment, ``icp`` measurement (N, 3: m, m, rad), the stated ICP yaw variance ``icp_var`` (rad^2)
    and ``ok`` (an accepted ICP step); ``uncovered``: steps left out, the truth not spanning them."""

    t: np.ndarray
    wheel: np.ndarray
    truth: np.ndarray
    icp: np.ndarray
    icp_var: np.ndarray
    ok: np.ndarray
    uncovered: int = 0


def step_table(run_dir: str | Path) -> StepTable:
    """The candidate steps of a run folder that the ground truth spans. CacheError / TrajectoryError /
    ValueError (naming the file) when the cache or the truth is missing or unreadable or spans no step."""
    run = Path(run_dir)
    cache = load_frontend(run / CACHE_NAME)
    gt_t, gt = read_tum(run / "ground_truth.tum")
    cands = cache["candidates"][1:]
    if not cands:
        raise ValueError(f"{run / CACHE_NAME}: fewer than two candidates")
    t = np.array([c.t for c in cache["candidates"]])
    odom = np.array([c.odom for c in cache["candidates"]])
    truth_pose, gap = interpolate_poses(gt_t, gt, t)
    covered = np.isfinite(gap[:-1]) & np.isfinite(gap[1:])
    if not covered.any():
        raise ValueError(f"{run / 'ground_truth.tum'}: covers none of the candidate steps "
                         f"({t[0]:.3f}..{t[-1]:.3f} s)")
    ok = np.array([c.icp is not None and c.icp.ok for c in cands])
    icp = np.array([c.icp.delta if c.icp is not None else np.full(3, np.nan) for c in cands])
    var = np.array([c.icp.covariance[2, 2] if c.icp is not None else np.nan for c in cands])
    return StepTable(t[1:][covered], relative_pose(odom[:-1], odom[1:])[covered],
                     relative_pose(truth_pose[:-1], truth_pose[1:])[covered], icp[covered], var[covered],
                     ok[covered], int((~covered).sum()))


def scale_fit(wheel, meas, var=None) -> tuple[float, float]:
    """Least squares ``meas = k wheel`` through the origin, weights 1 / ``var`` (None: equal):
    (k, a posteriori 1-sigma of k; NaN with fewer than two steps)."""
    w, m = np.asarray(wheel, dtype=np.float64), np.asarray(meas, dtype=np.float64)
    lam = np.ones_like(w) if var is None else 1.0 / np.asarray(var, dtype=np.float64)
    if len(w) < 2:
        return float("nan"), float("nan")
    sww = float((lam * w * w).sum())
    k = float((lam * w * m).sum()) / sww
    chi2 = float((lam * (m - k * w) ** 2).sum())
    return k, float(np.sqrt(chi2 / (len(w) - 1) / sww))


def yaw_report(tab: StepTable, min_rotation: float = 0.02, times=DEFAULT_TIMES, var_floor: float = 0.002,
               max_icp_yaw_sigma: float = 0.1) -> dict:
    """The numbers of the module doc as a dict (JSON-able). Defaults as ``backend.kinematics.calibration``
    in configs/slam.yaml: steps need ``min_rotation`` rad of wheel yaw and a stated ICP yaw sigma up to
    ``max_icp_yaw_sigma`` (rad); ``var_floor`` (rad) is added to that sigma in quadrature (``icp_sigma_floor``)."""
    use = (tab.ok & (np.abs(tab.wheel[:, 2]) >= min_rotation) & np.isfinite(tab.icp_var)
           & (tab.icp_var <= max_icp_yaw_sigma ** 2))
    w, m, tr = tab.wheel[use, 2], tab.icp[use, 2], tab.truth[use, 2]
    var = tab.icp_var[use] + var_floor ** 2
    k_true, _ = scale_fit(w, tr)
    sign = np.sign(w)
    out = {"steps": int(use.sum()), "uncovered_steps": tab.uncovered, "true_scale": k_true,
           "icp_over_truth": float((m * sign).sum() / (tr * sign).sum()) if use.any() else float("nan"),
           "icp_error_sd": float(np.std(m - tr)) if use.any() else float("nan"),
           "icp_stated_sigma_median": float(np.sqrt(np.median(tab.icp_var[use]))) if use.any() else float("nan"),
           "by_time": []}
    for t_end in times:
        c = tab.t[use] <= t_end
        kw, sw = scale_fit(w[c], m[c], var[c])
        ku, su = scale_fit(w[c], m[c])
        kt, _ = scale_fit(w[c], tr[c])
        out["by_time"].append({"until_s": float(t_end), "steps": int(c.sum()), "yaw_turned": float(np.abs(w[c]).sum()),
                               "weighted": kw, "weighted_sigma": sw, "weighted_error": kw / kt - 1.0,
                               "unweighted": ku, "unweighted_sigma": su, "unweighted_error": ku / kt - 1.0})
    return out


def turns(tab: StepTable, min_rotation: float = 0.02) -> list[np.ndarray]:
    """Row indices of each turn: a run of consecutive accepted steps turning the same way by at least
    ``min_rotation`` rad of wheel yaw (one 90 deg turn of lab_room = 4-5 candidate steps of 0.5 s)."""
    idx = np.flatnonzero(tab.ok & (np.abs(tab.wheel[:, 2]) >= min_rotation))
    if len(idx) == 0:
        return []
    sign = np.sign(tab.wheel[idx, 2])
    cut = np.flatnonzero((np.diff(idx) != 1) | (np.diff(sign) != 0)) + 1
    return np.split(idx, cut)


def turn_report(tab: StepTable, min_rotation: float = 0.02, min_turn: float = 0.5) -> dict:
    """Yaw summed over whole turns (:func:`turns`) of at least ``min_turn`` rad of wheel yaw: per turn the
    wheel, true and ICP yaw (rad) and their ratios; over the turns the rms, sd and mean of the ICP's turn
    error (rad, > 0: the ICP turned more), the ICP and true yaw scale of the turn sums (least squares
    through the origin, as :func:`scale_fit`) and the error of the ICP's. Summing beats the per-step
    noise only if the ICP errors of consecutive steps cancel: ``error_rms`` below ``rss_step_error`` (root
    sum of squares of a turn's step errors, mean over the turns) says they do, above it that they add up."""
    rows = []
    for g in turns(tab, min_rotation):
        w, tr, m = tab.wheel[g, 2].sum(), tab.truth[g, 2].sum(), tab.icp[g, 2].sum()
        if abs(w) < min_turn:
            continue
        rows.append({"t0": float(tab.t[g[0]]), "t1": float(tab.t[g[-1]]), "steps": len(g), "wheel": float(w),
                     "truth": float(tr), "icp": float(m), "truth_over_wheel": float(tr / w),
                     "icp_over_truth": float(m / tr),
                     "rss_step_error": float(np.sqrt(np.sum((tab.icp[g, 2] - tab.truth[g, 2]) ** 2)))})
    out = {"turns": rows, "count": len(rows)}
    if len(rows) < 2:
        return out | {"error_rms": float("nan"), "error_sd": float("nan"), "error_mean": float("nan"),
                      "rss_step_error": float("nan"),
                      "icp_scale": float("nan"), "icp_scale_sigma": float("nan"), "true_scale": float("nan"),
                      "icp_scale_error": float("nan")}
    w, tr, m = (np.array([r[k] for r in rows]) for k in ("wheel", "truth", "icp"))
    err = (m - tr) * np.sign(w)                            # > 0: the ICP turned more than the robot
    k_icp, s_icp = scale_fit(w, m)
    k_true, _ = scale_fit(w, tr)
    return out | {"error_rms": float(np.sqrt(np.mean(err ** 2))), "error_sd": float(np.std(err)),
                  "error_mean": float(np.mean(err)),
                  "rss_step_error": float(np.mean([r["rss_step_error"] for r in rows])),
                  "icp_scale": k_icp, "icp_scale_sigma": s_icp, "true_scale": k_true,
                  "icp_scale_error": k_icp / k_true - 1.0}


def format_report(name: str, rep: dict) -> list[str]:
    """Printable lines of one :func:`yaw_report`."""
    lines = [f"{name}: {rep['steps']} turning steps, true wheel yaw scale {rep['true_scale']:.4f}, "
             f"ICP yaw / truth {rep['icp_over_truth']:.4f}, ICP yaw error sd {rep['icp_error_sd']:.4f} rad "
             f"(stated sigma median {rep['icp_stated_sigma_median']:.4f})"]
    for row in rep["by_time"]:
        lines.append(f"  until {row['until_s']:6.0f} s: {row['steps']:3d} steps, {row['yaw_turned']:5.2f} rad turned; "
                     f"ICP-weighted k {row['weighted']:.4f} +- {row['weighted_sigma']:.4f} (error {row['weighted_error']:+.4f}), "
                     f"unweighted {row['unweighted']:.4f} +- {row['unweighted_sigma']:.4f} (error {row['unweighted_error']:+.4f})")
    return lines


def format_turns(rep: dict) -> list[str]:
    """Printable lines of one :func:`turn_report`."""
    lines = [f"  turn {r['t0']:6.1f}-{r['t1']:6.1f} s, {r['steps']} steps: wheel {r['wheel']:+.3f}, true {r['truth']:+.3f}, "
             f"ICP {r['icp']:+.3f} rad; true / wheel {r['truth_over_wheel']:.4f}, ICP / true {r['icp_over_truth']:.4f}"
             for r in rep["turns"]]
    lines.append(f"  {rep['count']} turns: ICP turn error rms {rep['error_rms']:.4f} rad, sd {rep['error_sd']:.4f}, "
                 f"mean {rep['error_mean']:+.4f} (root sum of a turn's squared step errors {rep['rss_step_error']:.4f}); "
                 f"k from the turn sums: ICP "
                 f"{rep['icp_scale']:.4f} +- {rep['icp_scale_sigma']:.4f}, true {rep['true_scale']:.4f} "
                 f"(error {rep['icp_scale_error']:+.4f})")
    return lines


def main(argv: list[str] | None = None) -> int:
    """``python -m mmwave_slam.eval.scale_check RUN_DIR...``: print :func:`yaw_report` of each run."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m mmwave_slam.eval.scale_check",
                                     description="ICP yaw vs wheel yaw vs ground truth over a run's candidate steps.")
    parser.add_argument("runs", nargs="+", help="run folders (frontend.npz + ground_truth.tum)")
    parser.add_argument("--min-rotation", type=float, default=0.02,
                        help="rad of wheel yaw a step needs (default %(default)s, calibration.min_rotation)")
    parser.add_argument("--turns", action="store_true",
                        help="also sum the yaw over each whole turn (turn_report: turns of >= 0.5 rad)")
    args = parser.parse_args(argv)
    for run in args.runs:
        try:
            tab = step_table(run)
        except (CacheError, TrajectoryError, ValueError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print("\n".join(format_report(run, yaw_report(tab, args.min_rotation))))
        if args.turns:
            print("\n".join(format_turns(turn_report(tab, args.min_rotation))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
