"""``mmwave-slam reoptimize DIR --config NEW.yaml [--out DIR2]``: rebuild an earlier run's graph.

Reads ``DIR/frontend.npz`` (:mod:`~mmwave_slam.eval.frontend_cache`) and ``DIR/metrics.json``.
When the new config leaves everything upstream of the graph unchanged (same ``frontend_hash``:
frontend section, kinematics, pose odometry, seed, robot, log file), the saved keyframe candidates
are replayed into a fresh backend with the new ``backend`` parameters (keyframe spacing, graph
kernels, loop closure) and the outputs are rewritten; the frontend does not run. Otherwise the run
is repeated from the log with the new config, and the reason is reported.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from mmwave_slam.backend.pipeline import SlamPipeline
from mmwave_slam.configs import ConfigError
from mmwave_slam.configs.robot import Robot, load_robot
from mmwave_slam.eval.frontend_cache import CACHE_NAME, CacheError, frontend_hash, load_frontend, save_frontend
from mmwave_slam.eval.run import RunContext, read_reference, run_log, write_outputs
from mmwave_slam.eval.run_metrics import json_default
from mmwave_slam.eval.slam_config import SlamConfig, load_slam_config
from mmwave_slam.eval.trajectory import read_tum
from mmwave_slam.mapping.slam_map import SlamMap


def reoptimize(run_dir: str | Path, config: str | Path | SlamConfig, out_dir: str | Path | None = None,
               robot: str | Path | Robot | None = None, progress: bool = True) -> dict:
    """Rebuild the graph of the run in ``run_dir`` with ``config``; outputs go to ``out_dir``
    (default: ``run_dir``, overwritten). Returns the new metrics; ``metrics["reoptimize"]`` says
    whether the frontend was reused or re-run and why. Raises ConfigError when the run is unusable."""
    run_dir = Path(run_dir)
    out = Path(out_dir) if out_dir is not None else run_dir
    cfg = config if isinstance(config, SlamConfig) else load_slam_config(config)
    try:
        old = json.loads((run_dir / "metrics.json").read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{run_dir}: not a run folder (metrics.json unreadable: {exc})") from None
    try:
        cache = load_frontend(run_dir / CACHE_NAME)
    except CacheError as exc:
        raise ConfigError(str(exc)) from None
    robot_obj = robot if isinstance(robot, Robot) else load_robot(robot or old["robot"])
    digest = frontend_hash(cfg, robot_obj, old["log"])
    if digest != cache["frontend_hash"]:
        why = ("the frontend config, kinematics, seed, robot or the log changed since the run "
               f"(frontend hash {cache['frontend_hash'][:12]} -> {digest[:12]}): re-running the frontend")
        print(why)
        reference = run_dir / "ground_truth.tum" if (run_dir / "ground_truth.tum").is_file() else None
        metrics = run_log(old["log"], out, robot_obj, cfg, reference=reference, progress=progress,
                          max_duration=old.get("metadata", {}).get("prefix_of_log_s"))
        metrics["reoptimize"] = {"frontend": "re-run", "reason": why, "source": str(run_dir)}
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=json_default))
        return metrics
    info = cache["info"]
    start = time.perf_counter()
    pipe = SlamPipeline(robot_obj, cfg, np.random.default_rng(cfg.pipeline.seed))
    smap = SlamMap(cfg.mapping).attach(pipe)
    pipe.replay(cache["candidates"], cache["frames"])
    pipe.finish()
    pipe.frontend.counts.update(info.get("counts", {}))
    for reason, n in info.get("dropped", {}).items():
        if not reason.startswith("error_"):
            pipe.frontend.drops[reason] += n
    backend_s = time.perf_counter() - start
    gt_t, gt = (read_tum(run_dir / "ground_truth.tum") if (run_dir / "ground_truth.tum").is_file()
                else (np.zeros(0), np.zeros((0, 3))))
    ctx = RunContext(old["log"], info.get("log_format", old.get("log_format", "")), robot_obj, cfg,
                     info.get("metadata", {}), info.get("duration_s", old["duration_s"]),
                     info.get("frontend_wall_s", 0.0) + backend_s, info.get("events", 0),
                     cache["scan_t"], cache["scan_odom"], gt_t, gt, info.get("damage"), reused_frontend=True)
    out.mkdir(parents=True, exist_ok=True)
    if out != run_dir:
        save_frontend(out / CACHE_NAME, cache["candidates"], cache["frames"], cache["scan_t"], cache["scan_odom"],
                      digest, info, scan_of=pipe.candidate_scan)
    try:
        metrics = write_outputs(pipe, smap, ctx, out)
    finally:
        pipe.close()
    metrics["reoptimize"] = {"frontend": "reused", "source": str(run_dir), "backend_wall_s": backend_s,
                             "previous_loops": old.get("loops"), "previous_keyframes": old.get("keyframes")}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=json_default))
    return metrics


__all__ = ["reoptimize", "read_reference"]
