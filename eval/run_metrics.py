"""The metrics of a run (metrics.json) and its one-screen summary.

:func:`run_metrics` collects the counts, timings and calibration of a finished
:class:`~mmwave_slam.backend.pipeline.SlamPipeline`; :func:`accuracy_metrics` scores trajectories against the
reference (ATE after SE(2) Umeyama alignment, RPE per metre); :func:`map_score` draws the map at the aligned
keyframe poses and scores it against the true world; :func:`summary_lines` prints it all.
"""

from __future__ import annotations

import resource
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mmwave_slam.backend.pipeline import STAGES, SlamPipeline
from mmwave_slam.eval import trajectory as tr
from mmwave_slam.mapping.slam_map import SlamMap

if TYPE_CHECKING:
    from mmwave_slam.eval.run import RunContext

RPE_DELTA = 1.0          # m, the RPE segment of metrics.json (eval/trajectory.py DEFAULT_RPE_DELTAS[0])
REFERENCE_MAX_DT = 0.05  # s, nearest-timestamp match to a sparse reference (CARMEN gfs poses: per laser line)


def summary_lines(m: dict) -> list[str]:
    """The one-screen summary of a metrics dict."""
    over = "".join(f" {k}={v}" for k, v in (m.get("config_overrides") or {}).items())
    lines = [f"log {m['log']} ({m['log_format']}), robot {m['robot']}, config {Path(str(m.get('config'))).name}{over}: "
             f"{m['duration_s']:.1f} s of data in "
             f"{m['wall_s']:.1f} s wall (real-time factor {m['real_time_factor']:.2f}), peak RSS {m['peak_rss_mb']:.0f} MB",
             *([f"CPU: pipeline {m['cpu_s']:.2f} s (real-time factor {m['real_time_factor_cpu']:.1f}), reading the log "
                f"{m['read_cpu_s']:.2f} s"] if m.get("cpu_s") and m.get("read_cpu_s") is not None else []),
             f"keyframes {m['keyframes']} of {m['candidates']} candidates; loops {m['loops']}",
             f"icp {m['icp']}", f"dropped {m['dropped'] or 'nothing'}"]
    if m.get("damage"):
        lines.append(f"LOG DAMAGED: {m['damage']}")
    if m.get("errors"):
        lines.append(f"errors ({sum(m['error_counts'].values())}): {m['errors'][:3]}")
    lat = m["latency_ms"].get("total", {})
    if lat.get("frames"):
        lines.append(f"latency per merged frame (ms): p50 {lat['p50_ms']:.1f} p95 {lat['p95_ms']:.1f} "
                     f"p99 {lat['p99_ms']:.1f} max {lat['max_ms']:.1f}")
    for name, acc in m.get("accuracy", {}).items():
        if "error" in acc:
            lines.append(f"{name:<16} {acc['error']}")
        else:
            lines.append(f"{name:<16} ATE rmse {acc['ate_rmse_m']:.3f} m (max {acc['ate_max_m']:.3f}), "
                         f"RPE {acc['rpe_percent']:.2f} %/m over {RPE_DELTA:g} m, {acc['matched']} poses")
    if "map" in m:
        mp = m["map"]
        lines.append(f"map vs true world: precision {mp['precision']:.3f} recall {mp['recall']:.3f} F1 {mp['f1']:.3f}")
    return lines


def accuracy_metrics(ctx: RunContext, trajectories: dict) -> dict:
    dense = len(ctx.gt_t) > 1 and np.median(np.diff(ctx.gt_t)) <= tr.DEFAULT_MAX_DT
    out = {}
    for name, (t, p) in trajectories.items():
        if len(t) < 2:
            continue
        try:
            assoc = (tr.associate(t, p, ctx.gt_t, ctx.gt, tr.DEFAULT_MAX_DT, "interpolate") if dense
                     else tr.associate(t, p, ctx.gt_t, ctx.gt, REFERENCE_MAX_DT, "nearest"))
            a = tr.ate(assoc, "se2")
            r = tr.rpe(assoc, RPE_DELTA)
        except tr.TrajectoryError as exc:
            out[name] = {"error": str(exc)}
            continue
        out[name] = {"ate_rmse_m": a.translation.rmse, "ate_max_m": a.translation.max,
                     "ate_rot_rmse_deg": float(np.degrees(a.rotation.rmse)), "rpe_percent": r.trans_percent,
                     "rpe_deg_per_m": r.rot_deg_per_m, "matched": a.matched, "unmatched": a.unmatched,
                     "alignment": [a.alignment.x, a.alignment.y, a.alignment.yaw],
                     "association": "interpolate" if dense else "nearest"}
    return out


def map_score(smap: SlamMap, ctx: RunContext, keys, kf_t, kf, world_name: str) -> dict:
    from mmwave_slam.eval.map_metrics import score_against_world
    from mmwave_slam.sim.world import load_world

    assoc = tr.associate(kf_t, kf, ctx.gt_t, ctx.gt, tr.DEFAULT_MAX_DT, "interpolate")
    aligned = tr.align(assoc.est, assoc.ref, "se2").apply(kf)
    grid = smap.redraw(dict(zip(keys, aligned)))
    world = load_world(world_name)
    tol = ctx.config.mapping.metrics.tolerance_cells
    score = score_against_world(grid.labels(ctx.config.mapping.export), grid.origin, grid.resolution, world, tol)
    return {**score.as_dict(), "world": world_name, "frame": "aligned to ground truth (se2)"}


def run_metrics(pipe: SlamPipeline, ctx: RunContext, kf_t, kf) -> dict:
    loops = pipe.backend.loop_counts()
    icp = {k[4:]: v for k, v in pipe.frontend.counts.items() if k.startswith("icp_")}
    return {"log": ctx.log_path, "log_format": ctx.log_format, "robot": ctx.robot.name,
            "config": str(ctx.config.path),
            "config_overrides": {k: v for k, v in ctx.config.overrides}, "metadata": ctx.metadata, "duration_s": ctx.duration_s,
            "wall_s": ctx.wall_s, "real_time_factor": ctx.duration_s / ctx.wall_s if ctx.wall_s > 0 else None,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "events": ctx.events, "merged_frames": len(pipe.frontend.frames),
            "candidates": len(pipe.frontend.candidates), "keyframes": len(kf),
            "loops": {"accepted": loops.get("accepted", 0),
                      "rejected": {k: v for k, v in loops.items() if k != "accepted" and v}, "searches": pipe.backend.loops.searches},
            "cpu_s": ctx.cpu_s, "real_time_factor_cpu": ctx.duration_s / ctx.cpu_s if ctx.cpu_s else None,
            "read_cpu_s": ctx.read_cpu_s,
            "icp": icp, "latency_ms": pipe.latency(), "latency_amortized_ms": amortized_latency(pipe, ctx.config.frontend.merge.accumulate.scans),
            "dropped": pipe.dropped(),
            "wheel_calibration": (pipe.frontend.calibration.report() if not ctx.reused_frontend else
                                  {"reused_frontend": True, "see": "the first run's metrics.json / frontend.npz info"}),
            "wheel_recalibration": pipe.backend.online.recalibration.report(),
            "counts": dict(pipe.frontend.counts), "errors": pipe.errors, "error_counts": dict(pipe.error_counts),
            "damage": ctx.damage, "log_warnings": ctx.log_warnings[:20], "reused_frontend": ctx.reused_frontend}


def graph_failures(pipe: SlamPipeline, mismatch: dict) -> dict:
    """Rolled-back iSAM2 updates (by reason), keyframes re-added on their wheel factor, loops dropped
    for a failed update, and keys the outputs could not pair with a keyframe."""
    graph = pipe.backend.graph
    loops = pipe.backend.loop_counts()
    return {"count": int(sum(graph.update_failures.values())), "reasons": dict(graph.update_failures),
            "messages": list(graph.failures), "wheel_fallbacks": getattr(pipe.backend.online, "wheel_fallbacks", 0),
            "bridged": getattr(pipe.backend.online, "bridged", 0),
            "refused": dict(getattr(pipe.backend.online, "refused", {})),
            "refused_messages": list(getattr(pipe.backend.online, "refused_messages", [])),
            "loops_dropped": int(loops.get("graph_update_failed", 0)),
            **{k: {"count": len(v), "keys": v[:20]} for k, v in mismatch.items()}}


def amortized_latency(pipe: SlamPipeline, window: int) -> dict:
    """Total latency per merged frame (ms) averaged over consecutive windows of ``window`` frames
    (the keyframe work spread over the frames of its candidate): p50 / p99 / max of the window means."""
    ms = sum(pipe.frontend.frames.latency_ms(s) for s in STAGES) if len(pipe.frontend.frames) else np.zeros(0)
    n = len(ms) // window
    if n == 0:
        return {"windows": 0, "window_frames": window}
    means = ms[: n * window].reshape(n, window).mean(axis=1)
    p50, p99 = np.percentile(means, [50, 99])
    return {"windows": n, "window_frames": window, "p50_ms": float(p50), "p99_ms": float(p99),
            "max_ms": float(means.max())}


def json_default(value):
    """JSON encoder fallback: numpy scalars and arrays as numbers and lists, anything else as text."""
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)
