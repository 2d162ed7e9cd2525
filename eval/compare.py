"""Comparison runs: dead reckoning, the graph pipeline and the particle-filter baseline on the same logs.

A :class:`Task` is one method on one log with one set of ``slam.yaml`` overrides (a sweep point).
Its :meth:`Task.key` hashes everything its result depends on (the log's path, size and mtime, the
method, robot, prefix length, overrides and the text of the config files it reads), and its outputs
go to ``DIR/tasks/<key>/``; ``result.json`` is written last (atomically), so an interrupted sweep
resumes with only the unfinished tasks. Tasks run in a local process pool (one fresh process per
task, so peak RSS is the task's own) or on a Dask distributed cluster (``--cluster ADDRESS``).
Scoring and the report (:mod:`mmwave_slam.eval.compare_report`) happen afterwards, in this process.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import resource
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import yaml

from mmwave_slam.configs import CONFIG_DIR, ConfigError

METHODS = ("dead_reckoning", "graph", "baseline", "baseline_tuned")
RESULT = "result.json"
GFS_SUFFIXES = (".clf.bz2", ".clf.gz", ".clf", ".log.bz2", ".log")


@dataclass(frozen=True)
class Task:
    """One run: ``method`` on ``log`` (absolute path) with ``overrides`` (dotted slam.yaml keys ->
    YAML values) for the graph pipeline; ``max_duration`` s of data (None: all)."""

    log: str
    method: str
    robot: str | None = None
    overrides: tuple[tuple[str, str], ...] = ()
    max_duration: float | None = None
    reference: str | None = None

    def key(self) -> str:
        """16 hex digits of SHA-256 over everything the result depends on."""
        st = os.stat(self.log)
        profiles = sorted(CONFIG_DIR.glob("slam*.yaml"))   # the robot's profile is one of these
        files = {"graph": profiles, "baseline": [CONFIG_DIR / "baseline.yaml", CONFIG_DIR / "slam.yaml"],
                 "baseline_tuned": [CONFIG_DIR / "baseline_tuned_lidar.yaml", CONFIG_DIR / "baseline_tuned_radar.yaml",
                                    CONFIG_DIR / "slam.yaml"],
                 "dead_reckoning": []}[self.method]
        if self.robot and Path(self.robot).is_file():
            files.append(Path(self.robot))
        blob = json.dumps({"task": asdict(self), "size": st.st_size, "mtime_ns": st.st_mtime_ns,
                           "configs": [Path(f).read_text() for f in files]}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def label(self) -> str:
        """Short human name: method plus the sweep point."""
        return self.method + "".join(f" {k}={v}" for k, v in self.overrides)


def parse_sweep(items: list[str] | None) -> list[tuple[tuple[str, str], ...]]:
    """``key=v1,v2`` strings -> every combination of the values (a list of override tuples; one
    empty tuple when nothing is swept). Keys are dotted slam.yaml paths. Raises ConfigError."""
    axes = []
    for item in items or []:
        key, sep, values = item.partition("=")
        vals = [v.strip() for v in values.split(",") if v.strip()]
        if not sep or not key.strip() or not vals:
            raise ConfigError(f"--sweep '{item}': expected section.key=v1,v2,...")
        axes.append([(key.strip(), v) for v in vals])
    return [tuple(combo) for combo in itertools.product(*axes)] if axes else [()]


def slam_config_with(overrides: Iterable[tuple[str, str]], path: Path | None = None) -> dict:
    """slam.yaml (or ``path``) as a dict with dotted ``overrides`` set (values parsed as YAML).
    Raises ConfigError for a key whose parent is not a section."""
    from mmwave_slam.eval.slam_config import config_data_with

    return config_data_with(overrides, path)


def check_overrides(overrides: tuple[tuple[str, str], ...], tmp: Path) -> None:
    """Validate a sweep point before any run starts (ConfigError naming the bad key)."""
    from mmwave_slam.eval.slam_config import load_slam_config

    tmp.parent.mkdir(parents=True, exist_ok=True)
    tmp.write_text(yaml.safe_dump(slam_config_with(overrides)))
    try:
        load_slam_config(tmp)
    finally:
        tmp.unlink(missing_ok=True)


def find_reference(log: str | Path) -> str | None:
    """Ground truth beside a CARMEN log: ``<stem>.gfs.log`` in the same folder (e.g. intel.gfs.log)."""
    log = Path(log)
    for suffix in GFS_SUFFIXES:
        if log.name.endswith(suffix):
            gfs = log.with_name(log.name[: -len(suffix)] + ".gfs.log")
            return str(gfs) if gfs.is_file() and gfs != log else None
    return None


def make_tasks(logs: list[str], robot: str | None, sweep: list[tuple[tuple[str, str], ...]],
               max_duration: float | None = None, methods: Iterable[str] = METHODS) -> list[Task]:
    """Every task of a comparison: each log x method, the graph pipeline once per sweep point."""
    tasks = []
    for log in logs:
        path = Path(log).resolve()
        if not path.exists():
            raise ConfigError(f"{log}: no such log")
        ref = find_reference(path)
        for method in methods:
            if method not in METHODS:
                raise ConfigError(f"unknown method '{method}' (one of {', '.join(METHODS)})")
            points = sweep if method == "graph" else [()]
            tasks += [Task(str(path), method, robot, point, max_duration, ref) for point in points]
    return tasks


# --- running one task (in a worker process) -----------------------------------------------------

def run_task(task: Task, out: str, key: str | None = None) -> dict:
    """Run one task into ``out/tasks/<key>/`` and return its result (also ``result.json``).
    ``key``: the task's key as computed when the sweep was planned (default: now). A failure is
    caught and returned as ``{"error": ...}`` (and not marked finished)."""
    key = key or task.key()
    tdir = Path(out) / "tasks" / key
    tdir.mkdir(parents=True, exist_ok=True)
    (tdir / "task.json").write_text(json.dumps(asdict(task), indent=2))
    start = time.perf_counter()
    try:
        info = RUNNERS[task.method](task, tdir)
    except Exception as exc:  # noqa: BLE001 - one failed run must not stop a sweep; reported in the table
        return {"task": asdict(task), "key": key, "label": task.label(), "error": f"{type(exc).__name__}: {exc}"}
    wall = time.perf_counter() - start
    result = {"task": asdict(task), "key": key, "label": task.label(), "wall_s": info.pop("wall_s", wall),
              "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, **info}
    d = result.get("duration_s")
    result["real_time_factor"] = d / result["wall_s"] if d and result["wall_s"] > 0 else None
    tmp = tdir / (RESULT + ".part")
    tmp.write_text(json.dumps(result, indent=2, default=_json))
    tmp.replace(tdir / RESULT)
    return result


def _open(task: Task):
    from mmwave_slam.io.logs import open_log

    log = open_log(task.log, task.robot, recover=True)
    if task.max_duration is not None and log.event_list:
        stop = log.start_s + task.max_duration
        n = len(log.event_list)
        log.event_list = [e for e in log.event_list if e.t <= stop]
        log.metadata["compare_prefix_cut"] = len(log.event_list) < n
    return log


def _run_dead_reckoning(task: Task, tdir: Path) -> dict:
    """Wheel (or logged) odometry alone; also writes the log's ground truth for scoring."""
    from mmwave_slam.eval import trajectory as tr
    from mmwave_slam.eval.recording import dead_reckoning
    from mmwave_slam.eval.run import read_reference
    from mmwave_slam.io.events import GroundTruthPose, OdometryPose, WheelSpeeds

    log = _open(task)
    t0 = time.perf_counter()
    if any(isinstance(e, WheelSpeeds) for e in log.event_list):
        t, poses = dead_reckoning(log.event_list, log.robot)
    else:
        odo = [e for e in log.event_list if isinstance(e, OdometryPose)]
        t, poses = np.array([e.t for e in odo]), np.array([(e.x, e.y, e.yaw) for e in odo]).reshape(-1, 3)
    wall = time.perf_counter() - t0
    if len(t) < 2:
        raise ValueError(f"{task.log}: no wheel speeds or odometry poses to dead-reckon")
    tr.write_tum(tdir / "trajectory.tum", t, poses)
    gt = [(e.t, e.x, e.y, e.yaw) for e in log.event_list if isinstance(e, GroundTruthPose)]
    if gt:
        arr = np.array(gt)
        tr.write_tum(tdir / "ground_truth.tum", arr[:, 0], arr[:, 1:])
    elif task.reference:
        rt, rp = read_reference(task.reference)
        rt = rt + float(log.metadata.get("ipc_minus_logger_s", 0.0))   # gfs stamps are logger time (docs/carmen.md)
        keep = (rt >= log.start_s) & (rt <= log.event_list[-1].t) if log.event_list else rt > -np.inf
        tr.write_tum(tdir / "ground_truth.tum", rt[keep], rp[keep])
    return {"wall_s": wall, "duration_s": log.duration_s, "world": log.metadata.get("world"),
            "robot": log.robot.name if log.robot else None, "events": len(log.event_list),
            "prefix": bool(log.metadata.get("compare_prefix_cut", False))}


def _run_graph(task: Task, tdir: Path) -> dict:
    from mmwave_slam.eval.run import run_log

    # The robot's own SLAM profile (slam.yaml for radars, slam_lidar.yaml for CARMEN lasers) + the sweep point.
    m = run_log(task.log, tdir, task.robot, None, progress=False, max_duration=task.max_duration,
                overrides=task.overrides)
    lat = m["latency_ms"].get("total", {})
    return {"wall_s": m["wall_s"], "duration_s": m["duration_s"], "keyframes": m["keyframes"],
            "loops": m["loops"]["accepted"], "latency_p50_ms": lat.get("p50_ms"), "latency_p99_ms": lat.get("p99_ms"),
            "damage": m.get("damage")}


def _run_baseline(task: Task, tdir: Path, profile: str = "thesis") -> dict:
    """The particle filter with the thesis's gmapping parameters (``thesis``: its matcher never
    accepts, see docs/baseline.md) or the profile tuned for the log's sensor (``tuned``)."""
    from mmwave_slam.baseline.config import load_baseline_config, profile_path
    from mmwave_slam.baseline.run import run_baseline, uses_laser

    log = _open(task)
    m = run_baseline(log, load_baseline_config(profile_path(profile, uses_laser(log))), tdir, progress=False)
    return {"wall_s": m["wall_time_s"], "duration_s": m["duration_s"], "particles": m["particles"],
            "profile": profile, "latency_p50_ms": m["update_latency_ms"]["p50"],
            "latency_p99_ms": m["update_latency_ms"]["p99"]}


RUNNERS: dict[str, Callable[[Task, Path], dict]] = {
    "dead_reckoning": _run_dead_reckoning, "graph": _run_graph, "baseline": _run_baseline,
    "baseline_tuned": lambda task, tdir: _run_baseline(task, tdir, "tuned")}


# --- executing many tasks -----------------------------------------------------------------------

@dataclass
class Execution:
    """What ``execute`` did: results by task key, the key of each task (in order; computed once,
    so an edit of a config file during the sweep does not orphan results), and which keys ran
    now / came from disk."""

    results: dict[str, dict] = field(default_factory=dict)
    keys: list[str] = field(default_factory=list)
    ran: list[str] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)


def load_result(out: str | Path, task: Task, key: str | None = None) -> dict | None:
    """The finished result of ``task`` (``key``: its key, default computed now) under ``out``, or None."""
    path = Path(out) / "tasks" / (key or task.key()) / RESULT
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def execute(tasks: list[Task], out: str | Path, workers: int = 1, cluster: str | None = None,
            progress: bool = True) -> Execution:
    """Run every unfinished task (local pool of ``workers`` processes, or the Dask cluster at
    ``cluster``); finished ones are read back from ``out/tasks``. Returns all results."""
    out = str(Path(out).resolve())
    ex = Execution(keys=[t.key() for t in tasks])
    todo: dict[str, Task] = {}
    for task, key in zip(tasks, ex.keys):
        done = load_result(out, task, key)
        if done is not None and "error" not in done:
            ex.results[key] = done
            ex.reused.append(key)
        else:
            todo.setdefault(key, task)
    bar = None
    if progress and todo:
        from tqdm import tqdm
        bar = tqdm(total=len(todo), unit="run", desc="compare")
    for result in (_dask(todo, out, cluster) if cluster else _pool(todo, out, workers)):
        ex.results[result["key"]] = result
        ex.ran.append(result["key"])
        if bar is not None:
            bar.set_postfix_str(result.get("label", result["task"]["method"])[:40])
            bar.update(1)
    if bar is not None:
        bar.close()
    return ex


def _pool(todo: dict[str, Task], out: str, workers: int):
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    if not todo:
        return
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max(1, workers), mp_context=ctx, max_tasks_per_child=1) as pool:
        futures = [pool.submit(run_task, t, out, k) for k, t in todo.items()]
        for fut in as_completed(futures):
            yield fut.result()


def _dask(todo: dict[str, Task], out: str, address: str):
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise ConfigError("--cluster needs Dask distributed, which is not installed: "
                          "pip install 'distributed' (or run without --cluster for the local process pool)") from None
    if not todo:
        return
    with Client(address) as client:
        futures = [client.submit(run_task, t, out, k, pure=False) for k, t in todo.items()]
        for fut in as_completed(futures):
            yield fut.result()


def compare(logs: list[str], out: str | Path, robot: str | None = None, sweep: list[str] | None = None,
            workers: int = 1, cluster: str | None = None, max_duration: float | None = None,
            progress: bool = True, methods: Iterable[str] = METHODS) -> tuple[list[dict], Execution]:
    """The whole comparison: run (or reuse) every task, score, write report.md, metrics.json and
    the PNGs into ``out``. Returns the per-log scores and the execution record."""
    from mmwave_slam.eval.compare_report import score_log, write_report
    from mmwave_slam.eval.plots import plot_log

    out = Path(out).resolve()
    points = parse_sweep(sweep)
    for point in points:
        if point:
            check_overrides(point, out / "tasks" / ".check_slam.yaml")
    tasks = make_tasks(logs, robot, points, max_duration, methods)
    ex = execute(tasks, out, workers, cluster, progress)
    scores, figures = [], {}
    for log in dict.fromkeys(t.log for t in tasks):
        results = [ex.results[k] for t, k in zip(tasks, ex.keys) if t.log == log and k in ex.results]
        score = score_log(results, out)
        figures[log] = plot_log(score, out)
        scores.append(score)
    write_report(scores, out, figures, len(ex.ran), len(ex.reused))
    return scores, ex


def report_only(out: str | Path) -> list[dict]:
    """Re-score and re-write report.md, metrics.json and the PNGs from the finished results in
    ``out/tasks`` (nothing runs; e.g. after a change of the scoring or of a plot)."""
    from mmwave_slam.eval.compare_report import score_log, write_report
    from mmwave_slam.eval.plots import plot_log

    out = Path(out).resolve()
    results = []
    for path in sorted((out / "tasks").glob(f"*/{RESULT}")):
        try:
            results.append(json.loads(path.read_text()))
        except json.JSONDecodeError:
            continue
    if not results:
        raise ConfigError(f"{out}/tasks: no finished runs to report on")
    scores, figures = [], {}
    for log in sorted({r["task"]["log"] for r in results}):
        score = score_log([r for r in results if r["task"]["log"] == log], out)
        figures[log] = plot_log(score, out)
        scores.append(score)
    write_report(scores, out, figures, 0, len(results))
    return scores


def _json(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return str(value)


__all__ = ["Task", "METHODS", "parse_sweep", "slam_config_with", "check_overrides", "find_reference", "make_tasks",
           "run_task", "execute", "load_result", "Execution", "compare", "report_only"]
