"""Scoring and reporting of comparison runs (:mod:`mmwave_slam.eval.compare`), all methods alike.

Every trajectory (:func:`trajectory_file` of its task) is associated with the log's ground truth (the
dead-reckoning task writes it: the log's GroundTruthPose events, or the CARMEN gfs poses), aligned
by SE(2) Umeyama, and scored: ATE RMSE (m), RPE (% per metre over 1 m), and, when the log names a
simulator world, map precision / recall / F1 of its ``map.pgm`` moved by that same alignment onto
the world's true grid. ``report.md`` has one table per log; ``metrics.json`` everything.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mmwave_slam.eval import trajectory as tr

RPE_DELTA = 1.0          # m, as metrics.json of `run` (eval/run_metrics.py RPE_DELTA)
SPARSE_MAX_DT = 0.05     # s, nearest match to a sparse reference (eval/run.py REFERENCE_MAX_DT)
TOLERANCE_CELLS = 1      # true-grid cells, as configs/slam.yaml mapping.metrics.tolerance_cells


def warp_labels(labels: np.ndarray, origin, resolution: float, alignment: tr.Alignment, shape, t_origin,
                t_resolution: float, fill: int) -> np.ndarray:
    """A map in the estimate's frame looked up at the cell centres of a target (world) grid moved
    back through ``alignment`` (estimate -> world; nearest cell; ``fill`` outside)."""
    h, w = shape
    x = t_origin[0] + (np.arange(w) + 0.5) * t_resolution
    y = t_origin[1] + (np.arange(h) + 0.5) * t_resolution
    gx, gy = np.meshgrid(x - alignment.x, y - alignment.y)
    c, s = np.cos(alignment.yaw), np.sin(alignment.yaw)
    ex, ey = (c * gx + s * gy) / alignment.scale, (-s * gx + c * gy) / alignment.scale
    j = np.floor((ex - origin[0]) / resolution).astype(np.int64)
    i = np.floor((ey - origin[1]) / resolution).astype(np.int64)
    ok = (i >= 0) & (i < labels.shape[0]) & (j >= 0) & (j < labels.shape[1])
    out = np.full(shape, fill, dtype=labels.dtype)
    out[ok] = labels[i[ok], j[ok]]
    return out


def score_trajectory(t, est, gt_t, gt) -> dict:
    """ATE / RPE of one trajectory against the reference, plus per-pose error over distance."""
    dense = len(gt_t) > 1 and np.median(np.diff(gt_t)) <= tr.DEFAULT_MAX_DT
    assoc = (tr.associate(t, est, gt_t, gt, tr.DEFAULT_MAX_DT, "interpolate") if dense
             else tr.associate(t, est, gt_t, gt, SPARSE_MAX_DT, "nearest"))
    a = tr.ate(assoc, "se2")
    r = tr.rpe(assoc, RPE_DELTA)
    al = a.alignment
    return {"ate_rmse_m": a.translation.rmse, "ate_max_m": a.translation.max,
            "ate_rot_rmse_deg": float(np.degrees(a.rotation.rmse)), "rpe_percent": r.trans_percent,
            "rpe_deg_per_m": r.rot_deg_per_m, "matched": a.matched, "unmatched": a.unmatched,
            "alignment": [al.x, al.y, al.yaw], "distance_m": tr.path_distance(assoc.ref).tolist(),
            "error_m": a.trans_errors.tolist()}


def score_map_file(map_yaml: Path, alignment: list[float], world) -> dict:
    """Precision / recall / F1 of a saved map moved by ``alignment`` (x, y, yaw) onto ``world``."""
    from mmwave_slam.eval.map_metrics import score_map
    from mmwave_slam.mapping.grid import UNKNOWN
    from mmwave_slam.mapping.map_io import load_map

    m = load_map(map_yaml)
    labels = m.labels()
    occ, t_origin = world.occupancy(m.resolution)
    free = world.free_space(m.resolution)
    warped = warp_labels(labels, m.origin, m.resolution, tr.Alignment(*alignment), occ.shape, t_origin,
                         m.resolution, UNKNOWN)
    s = score_map(warped, t_origin, m.resolution, occ, t_origin, m.resolution, free, TOLERANCE_CELLS)
    return {"precision": s.precision, "recall": s.recall, "f1": s.f1, "free_recall": s.free_recall,
            "false_free": s.false_free, "resolution": m.resolution}


def score_log(results: list[dict], out: Path) -> dict:
    """Score every finished task of one log; returns {"log", "world", "rows": [...]} (rows keep
    the task result plus its scores, or an ``error``)."""
    tdir = out / "tasks"
    dr = next((r for r in results if r["task"]["method"] == "dead_reckoning" and "error" not in r), None)
    gt_path = tdir / dr["key"] / "ground_truth.tum" if dr else None
    world_name = dr.get("world") if dr else None
    world = None
    if world_name:
        from mmwave_slam.sim.world import load_world
        world = load_world(world_name)
    gt = tr.read_tum(gt_path) if gt_path is not None and gt_path.is_file() else None
    rows = []
    for r in sorted(results, key=lambda r: (METHOD_ORDER.get(r["task"]["method"], 9), r.get("label", ""))):
        row = dict(r)
        if "error" not in r and gt is not None:
            folder = tdir / r["key"]
            try:
                t, est = tr.read_tum(trajectory_file(folder))
                row["accuracy"] = score_trajectory(t, est, *gt)
            except (tr.TrajectoryError, OSError) as exc:
                row["accuracy"] = {"error": str(exc)}
            if world is not None and (folder / "map.yaml").is_file() and "alignment" in row["accuracy"]:
                row["map"] = score_map_file(folder / "map.yaml", row["accuracy"]["alignment"], world)
        rows.append(row)
    cut = bool(dr and dr.get("prefix"))
    return {"log": results[0]["task"]["log"], "world": world_name, "ground_truth": str(gt_path) if gt is not None else None,
            "prefix_s": results[0]["task"]["max_duration"] if cut else None,
            "data_s": dr.get("duration_s") if dr else None, "rows": rows}


METHOD_ORDER = {"dead_reckoning": 0, "graph": 1, "baseline": 2, "baseline_tuned": 3}


def trajectory_file(folder: Path) -> Path:
    """The trajectory scored for a task: the graph's pose at every input scan
    (``trajectory_scans.tum``, keyframes moved by odometry) when written, else ``trajectory.tum``
    (dead reckoning; the baseline's best particle at its updates)."""
    scans = folder / "trajectory_scans.tum"
    return scans if scans.is_file() else folder / "trajectory.tum"


def _fmt(v, spec: str) -> str:
    return "—" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


def table(log_score: dict) -> list[str]:
    """Markdown table of one log's rows."""
    lines = ["| method | ATE RMSE m | RPE %/m | map F1 | wall s | real-time factor | peak RSS MB | p99 ms |",
             "|---|---|---|---|---|---|---|---|"]
    for row in log_score["rows"]:
        if "error" in row:
            lines.append(f"| {row['task']['method']} | failed: {row['error'][:80]} | | | | | | |")
            continue
        acc, mp = row.get("accuracy", {}), row.get("map", {})
        lines.append(f"| {row['label']} | {_fmt(acc.get('ate_rmse_m'), '.3f')} | {_fmt(acc.get('rpe_percent'), '.2f')} | "
                     f"{_fmt(mp.get('f1'), '.3f')} | {_fmt(row.get('wall_s'), '.1f')} | "
                     f"{_fmt(row.get('real_time_factor'), '.1f')} | {_fmt(row.get('peak_rss_mb'), '.0f')} | "
                     f"{_fmt(row.get('latency_p99_ms'), '.1f')} |")
    return lines


def write_report(scores: list[dict], out: Path, figures: dict[str, list[str]], ran: int, reused: int) -> Path:
    """``report.md`` (a table and the figures per log) and ``metrics.json`` in ``out``."""
    lines = ["# Comparison report", "",
             f"{ran} runs executed now, {reused} reused from `tasks/` (finished earlier). Trajectories "
             "aligned to ground truth by SE(2) Umeyama; RPE over 1 m segments; map F1 of each map moved by its "
             f"trajectory's alignment onto the true world grid ({TOLERANCE_CELLS}-cell tolerance). Wall time is "
             "the method's processing loop; peak RSS is the whole task process (imports included); p99 is per "
             "merged frame (graph) or per filter update (baseline).", ""]
    for s in scores:
        name = Path(s["log"]).name
        extra = f", first {s['prefix_s']:g} s only (prefix)" if s["prefix_s"] else ""
        extra += f", {s['data_s']:.0f} s of data" if s.get("data_s") else ""
        lines += [f"## {name}", "", f"log `{s['log']}`{extra}; world {s['world'] or '— (no true map)'}; "
                  f"ground truth {'`' + s['ground_truth'] + '`' if s['ground_truth'] else 'none'}", ""]
        lines += table(s) + [""]
        lines += [f"![{f}]({f})" for f in figures.get(s["log"], [])] + [""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    slim = [{**s, "rows": [{k: v for k, v in r.items() if k != "accuracy"} | {"accuracy": _slim(r.get("accuracy"))}
                           for r in s["rows"]]} for s in scores]
    (out / "metrics.json").write_text(json.dumps(slim, indent=2, default=str))
    return path


def _slim(acc: dict | None) -> dict | None:
    return None if acc is None else {k: v for k, v in acc.items() if k not in ("distance_m", "error_m")}


def summary_table(scores: list[dict]) -> str:
    """The one-screen summary: every log's table, plain text."""
    out = []
    for s in scores:
        out.append(f"{Path(s['log']).name}" + (f" (first {s['prefix_s']:g} s)" if s["prefix_s"] else ""))
        out += ["  " + line for line in table(s) if not line.startswith("|---")]
    return "\n".join(out)


__all__ = ["warp_labels", "score_trajectory", "score_map_file", "score_log", "table", "write_report", "summary_table"]
