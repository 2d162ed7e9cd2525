"""Long repeated-route run: iSAM2 update time, loops, memory and ATE as the run grows.

``python -m mmwave_slam.eval.long_run --minutes 30 --seed 1 --out DIR`` simulates ``thesis_corridor``
with ``thesis_3radar`` for M minutes with the route driven back and forth (sim config
``motion.at_route_end: repeat``, set by ``model_copy`` so the shared YAML is untouched), feeds every
event to a :class:`~mmwave_slam.backend.pipeline.SlamPipeline` with a
:class:`~mmwave_slam.mapping.slam_map.SlamMap` attached (as ``mmwave-slam run`` does), and reports per
quarter and per 5-minute window of data time:

* iSAM2 ``update()`` wall time (ms, p50/p99/max; every call of ``PoseGraph.update`` attributed to the
  keyframe whose ``add`` made it, i.e. keyframe updates and loop-factor updates), the per-keyframe
  graph and loop-search wall time, keyframes and accepted loops (by the querying keyframe's time);
* resident set size (MiB, psutil) when the data time crosses the window end and the peak so far;
* ATE RMSE (m) of the keyframes in the window, both the final (batch) poses and the online poses
  (iSAM2 estimate right after each keyframe), after one SE(2) alignment of the whole run.

The command line simulates in a spawned child process into ``DIR/long_run.mcap`` and streams that
recording back (``open_log(...).events()``), so the RSS columns are the pipeline's own memory;
``--bag FILE`` streams an earlier recording instead (``--minutes`` / ``--seed`` are then the file's).
Memory composition at the end (bytes of numpy arrays held by the simulated events - 0 when streamed -,
the keyframe / candidate scans, the frame records) is reported so a growth can be attributed. Wall times depend on
the machine's load; the process CPU time is reported beside the wall time.
"""

from __future__ import annotations

import argparse
import json
from array import array
import resource
import sys
import time
from dataclasses import fields, is_dataclass
from pathlib import Path

import numpy as np
import psutil

from mmwave_slam.configs.robot import Robot, load_robot
from mmwave_slam.backend.spill_rows import SpillRows
from mmwave_slam.eval import trajectory as tr
from mmwave_slam.eval.slam_config import SlamConfig, load_slam_config
from mmwave_slam.io.events import GroundTruthPose
from mmwave_slam.io.logs import Log, open_log
from mmwave_slam.mapping.slam_map import SlamMap
from mmwave_slam.sim.config import load_sim_config
from mmwave_slam.sim.simulator import SimulatedRun, simulate
from mmwave_slam.sim.world import load_world

WINDOW_S = 300.0        # s, the "per 5 minutes" windows of the issue
QUARTERS = 4            # the "per quarter" rows of the issue
MIB = 1024.0 * 1024.0
STAT_KEYS = ("p50_ms", "p99_ms", "max_ms")


def simulate_long(minutes: float, seed: int, world: str = "thesis_corridor",
                  robot: Robot | str = "thesis_3radar") -> SimulatedRun:
    """Simulate ``minutes`` of ``robot`` driving the default route of ``world`` back and forth."""
    if not np.isfinite(minutes) or minutes <= 0:
        raise ValueError(f"minutes must be a positive number, got {minutes}")
    rob = robot if isinstance(robot, Robot) else load_robot(robot)
    sc = load_sim_config()
    sc = sc.model_copy(update={"motion": sc.motion.model_copy(update={"at_route_end": "repeat"})})
    return simulate(load_world(world), rob, minutes * 60.0, seed=seed, config=sc)


def simulate_to_bag(minutes: float, seed: int, path: str | Path) -> Path:
    """:func:`simulate_long` in a child process (spawned, so this process never holds the simulated
    events) written to the MCAP ``path``; returns the path. Raises ValueError for bad input."""
    import multiprocessing

    if not np.isfinite(minutes) or minutes <= 0:
        raise ValueError(f"minutes must be a positive number, got {minutes}")
    proc = multiprocessing.get_context("spawn").Process(target=_write_sim, args=(minutes, seed, str(path)))
    proc.start()
    proc.join()
    if proc.exitcode != 0:
        raise OSError(f"simulation process failed (exit code {proc.exitcode})")
    return Path(path)


def _write_sim(minutes: float, seed: int, path: str) -> None:
    from mmwave_slam.io.bags import write_bag

    run = simulate_long(minutes, seed)
    write_bag(path, run.events, run.robot_name, {"world": run.world_name, "seed": run.seed,
                                                 "duration_s": run.duration_s, "source": "simulator",
                                                 "route_at_end": run.config.motion.at_route_end})


def _facts(run: SimulatedRun | Log) -> dict:
    """World, robot, seed, duration (s), route mode of a simulated run or of its recording."""
    if isinstance(run, SimulatedRun):
        return {"world": run.world_name, "robot": run.robot_name, "seed": run.seed, "duration_s": run.duration_s,
                "route_at_end": run.config.motion.at_route_end}
    m = run.metadata
    return {"world": m.get("world"), "robot": run.robot_name, "seed": m.get("seed"),
            "duration_s": float(m.get("duration_s", run.duration_s)), "route_at_end": m.get("route_at_end")}


def _stats(ms) -> dict:
    a = np.asarray(ms, dtype=np.float64)
    if a.size == 0:
        return {"n": 0, **{k: float("nan") for k in STAT_KEYS}}
    p50, p99 = np.percentile(a, [50, 99])
    return {"n": int(a.size), "p50_ms": float(p50), "p99_ms": float(p99), "max_ms": float(a.max())}


def _rss_mib() -> float:
    return psutil.Process().memory_info().rss / MIB


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0   # ru_maxrss is KiB on Linux


def array_bytes(objs, depth: int = 3, seen: set | None = None) -> int:
    """Bytes of the numpy arrays reachable from ``objs`` through dataclass fields, lists, tuples and
    dicts (up to ``depth`` levels; each array counted once)."""
    seen = set() if seen is None else seen
    total, stack = 0, [(o, depth) for o in objs]
    while stack:
        obj, d = stack.pop()
        if id(obj) in seen:
            continue
        seen.add(id(obj))
        if isinstance(obj, np.ndarray):
            total += obj.nbytes
        elif d > 0 and is_dataclass(obj):
            stack.extend((getattr(obj, f.name, None), d - 1) for f in fields(obj))
        elif d > 0 and isinstance(obj, (list, tuple)):
            stack.extend((v, d - 1) for v in obj)
        elif d > 0 and isinstance(obj, dict):
            stack.extend((v, d - 1) for v in obj.values())
    return total


def run_long(run: SimulatedRun | Log, config: SlamConfig | None = None, window_s: float = WINDOW_S,
             quarters: int = QUARTERS, robot: Robot | None = None, probe_at: tuple[float, ...] = ()) -> dict:
    """Run the graph pipeline over ``run`` (a simulated run in memory, or its recording opened with
    ``open_log``: streamed) and return the report dict (see the module doc). ``probe_at``: data times
    (s) at which the bytes held per structure are counted (``eval.memory_probe``; a time past the
    data's end probes after ``finish``), reported under ``probes``."""
    cfg = config or load_slam_config()
    facts = _facts(run)
    rob = robot or load_robot(facts["robot"])
    from mmwave_slam.backend.pipeline import SlamPipeline

    pipe = SlamPipeline(rob, cfg, np.random.default_rng(cfg.pipeline.seed))
    smap = SlamMap(cfg.mapping).attach(pipe)
    graph = pipe.backend.graph
    # flat typed arrays (8 bytes an entry), so the measuring tool is not what grows
    upd_index = array("q")         # len(graph.update_seconds) after each keyframe's work (exact at any lag)
    nodes = array("q")             # graph nodes after each keyframe (= keyframes without the reduced graph)
    factors = array("q")           # graph factors after each keyframe's work
    pipe.on_keyframe.append(lambda u: (upd_index.append(u.graph_updates), nodes.append(u.graph_nodes),
                                       factors.append(graph.factor_count)))
    dur = facts["duration_s"]
    edges = {"quarter": np.linspace(0.0, dur, quarters + 1)[1:],
             "window": np.append(np.arange(window_s, dur - 1e-9, window_s), dur)}
    marks = {k: [] for k in edges}           # (rss, peak, reduced-graph outcomes so far) at each edge crossing
    rss_start = _rss_mib()
    gt = SpillRows(4, prefix="mmwave-gt-")   # ground truth t, x, y, yaw per pose event (on disk: not our RSS)
    probes: list[dict] = []
    todo = sorted(float(t) for t in probe_at)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    n_events = 0
    for ev in run.events if isinstance(run, SimulatedRun) else run.events():
        n_events += 1
        while todo and ev.t >= todo[0]:
            probes.append(_probe(todo.pop(0), pipe, smap))
        for k, e in edges.items():
            while len(marks[k]) < len(e) and ev.t >= e[len(marks[k])]:
                marks[k].append((_rss_mib(), _peak_mib(), _outcomes(pipe)))
        if isinstance(ev, GroundTruthPose):
            gt.append((ev.t, ev.x, ev.y, ev.yaw))
        pipe.process(ev)
    final = pipe.finish()
    while todo:
        probes.append(_probe(todo.pop(0), pipe, smap))
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    for k, e in edges.items():
        while len(marks[k]) < len(e):
            marks[k].append((_rss_mib(), _peak_mib(), _outcomes(pipe)))
    upd_ms = np.asarray(graph.update_seconds) * 1e3
    kf_t = np.array([u.t for u in pipe.updates])
    # Every update() call belongs to the keyframe whose add made it (loop-factor updates included).
    upd_kf = np.searchsorted(np.asarray(upd_index), np.arange(upd_ms.size), side="right")
    upd_t = kf_t[np.minimum(upd_kf, len(kf_t) - 1)] if len(kf_t) else np.zeros(upd_ms.size)
    graph_ms = np.array([u.graph_ms for u in pipe.updates])
    loop_ms = np.array([u.loop_ms for u in pipe.updates])
    loop_t = np.array([u.t for u in pipe.updates for r in u.loops if r.reason == "accepted"])
    err_final, err_online, err_t = _ate_errors(pipe, final, gt.array())
    rows = {}
    for k, e in edges.items():
        lo = np.concatenate([[0.0], e[:-1]])
        hi = e.copy()
        hi[-1] = np.inf                                  # the last row takes the end-of-data keyframes
        rows[k] = [_row(a, b, upd_t, upd_ms, kf_t, graph_ms, loop_ms, loop_t, err_t, err_final, err_online, m)
                   for a, b, m in zip(lo, hi, marks[k])]
        before: dict = {}
        for r, b, m in zip(rows[k], hi, marks[k]):    # graph nodes and factors when the window ends
            last = int(np.searchsorted(kf_t, b)) - 1 if len(nodes) and kf_t[0] < b else -1
            r["nodes"] = int(nodes[last]) if last >= 0 else 0
            r["factors"] = int(factors[last]) if last >= 0 else 0
            r["reduced_graph"] = {n: c - before.get(n, 0) for n, c in m[2].items() if c != before.get(n, 0)}
            before = m[2]
        rows[k][-1]["t1_s"] = float(e[-1])
    return {**facts, "streamed": not isinstance(run, SimulatedRun), "events": n_events,
            "pipeline_wall_s": wall, "pipeline_cpu_s": cpu, "real_time_factor": dur / wall,
            "real_time_factor_cpu": dur / cpu if cpu > 0 else None,
            "keyframes": len(pipe.updates), "nodes": len(graph.keys), "factors": len(graph.factors()),
            "reduced_graph": dict(pipe.backend.reduced.outcomes) if pipe.backend.reduced is not None else None,
            "isam_updates": int(upd_ms.size),
            "isam_update_ms": _stats(upd_ms), "graph_ms_per_keyframe": _stats(graph_ms),
            "loop_ms_per_keyframe": _stats(loop_ms), "loops": pipe.backend.loop_counts(),
            "ate_rmse_final_m": _rmse(err_final), "ate_rmse_online_m": _rmse(err_online),
            "rss_mib_pipeline_start": rss_start, "rss_mib_end": _rss_mib(), "peak_rss_mib": _peak_mib(),
            "memory_mib": _composition(run, pipe, smap, n_events), "dropped": pipe.dropped(), "errors": len(pipe.errors),
            "quarters": rows["quarter"], "windows": rows["window"], "probes": probes}


def _probe(t: float, pipe, smap: SlamMap) -> dict:
    """RSS (MiB), keyframes, graph nodes and MiB per structure (``memory_probe``) at data time ``t``."""
    from mmwave_slam.eval.memory_probe import malloc_bytes, probe

    cpu = time.process_time()
    mib = {k: v / MIB for k, v in probe(pipe, smap).items()}
    return {"t_s": t, "rss_mib": _rss_mib(), "malloc_mib": {k: v / MIB for k, v in malloc_bytes().items()}, "keyframes": len(pipe.updates), "candidates": len(pipe.frontend.candidates),
            "nodes": len(pipe.backend.graph.keys), "probe_cpu_s": time.process_time() - cpu, "mib": mib}


def _outcomes(pipe) -> dict:
    """The reduced graph's outcome counters so far (empty while the full graph runs)."""
    reduced = pipe.backend.reduced
    return dict(reduced.outcomes) if reduced is not None else {}


def _ate_errors(pipe, final: dict, g: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-keyframe translation error (m) of the final and the online poses after one SE(2)
    alignment each, and the keyframe times (s); empty when there is no ground truth (``g``: (N, 4)
    rows t, x, y, yaw)."""
    keys = [u for u in pipe.updates if u.key in final]
    if len(keys) < 2 or len(g) < 2:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    t = np.array([u.t for u in keys])
    out = []
    for poses in (np.array([final[u.key] for u in keys]), np.array([u.pose for u in keys])):
        assoc = tr.associate(t, poses, g[:, 0], g[:, 1:], tr.DEFAULT_MAX_DT, "interpolate")
        res = tr.ate(assoc, "se2")
        err = np.full(len(t), np.nan)
        err[assoc.est_index] = res.trans_errors
        out.append(err)
    return out[0], out[1], t


def _rmse(err) -> float:
    e = np.asarray(err)[np.isfinite(err)]
    return float(np.sqrt(np.mean(e * e))) if e.size else float("nan")


def _row(a, b, upd_t, upd_ms, kf_t, graph_ms, loop_ms, loop_t, err_t, err_f, err_o, mark) -> dict:
    u, k, e = (upd_t >= a) & (upd_t < b), (kf_t >= a) & (kf_t < b), (err_t >= a) & (err_t < b)
    return {"t0_s": float(a), "t1_s": float(b), "keyframes": int(k.sum()),
            "loops_accepted": int(((loop_t >= a) & (loop_t < b)).sum()),
            "isam_update_ms": _stats(upd_ms[u]), "graph_ms_per_keyframe": _stats(graph_ms[k]),
            "loop_ms_per_keyframe": _stats(loop_ms[k]),
            "ate_rmse_final_m": _rmse(err_f[e]), "ate_rmse_online_m": _rmse(err_o[e]),
            "rss_mib": mark[0], "peak_rss_mib": mark[1]}


def _composition(run: SimulatedRun | Log, pipe, smap: SlamMap, n_events: int) -> dict:
    """MiB of numpy arrays held by each long-lived list (each array counted once, in this order);
    the gtsam graph and Python object overhead are not arrays and not in it. ``scan_store_on_disk``:
    the pipeline's scan file (disk, not RAM); ``sim_events`` is 0 for a streamed recording."""
    seen: set = set()
    held = run.events if isinstance(run, SimulatedRun) else []
    return {"sim_events": array_bytes(held, seen=seen) / MIB,
            "keyframe_scans": array_bytes([u.keyframe for u in pipe.updates.held()], seen=seen) / MIB,
            "candidate_scans": array_bytes(pipe.frontend.candidates.held(), seen=seen) / MIB,
            "frame_records": pipe.frontend.frames.nbytes() / MIB,
            "map_grid": array_bytes([vars(smap.grid)], seen=seen) / MIB,
            "place_descriptors": array_bytes([pipe.backend.loops.places._desc, pipe.backend.loops.places._ring],
                                             seen=seen) / MIB,
            "scan_store_on_disk": pipe.store.nbytes / MIB,
            "counts": {"events": n_events, "keyframes": len(pipe.updates),
                       "candidates": len(pipe.frontend.candidates), "frames": len(pipe.frontend.frames)}}


def table(report: dict, part: str = "quarters") -> list[str]:
    """Text table of one breakdown (``quarters`` or ``windows``) of a report."""
    head = (f"{'data s':>11} {'kf':>5} {'nodes':>5} {'facts':>5} {'loops':>5} {'upd':>5} {'iSAM2 p50/p99/max ms':>22} "
            f"{'loop p99':>8} {'ATE fin/onl m':>14} {'RSS MiB':>8} {'peak':>6}")
    lines = [head]
    for r in report[part]:
        s = r["isam_update_ms"]
        lines.append(f"{r['t0_s']:5.0f}-{r['t1_s']:<5.0f} {r['keyframes']:5d} {r.get('nodes', 0):5d} {r.get('factors', 0):5d} {r['loops_accepted']:5d} "
                     f"{s['n']:5d} {s['p50_ms']:7.2f}/{s['p99_ms']:6.1f}/{s['max_ms']:6.1f}  "
                     f"{r['loop_ms_per_keyframe']['p99_ms']:8.1f} "
                     f"{r['ate_rmse_final_m']:6.3f}/{r['ate_rmse_online_m']:6.3f} "
                     f"{r['rss_mib']:8.0f} {r['peak_rss_mib']:6.0f}")
    return lines


def probe_table(probes: list[dict]) -> list[str]:
    """Text table of the probes: MiB per structure at each probe time, and the growth between the
    first and the last probe (total and per keyframe)."""
    names = list(probes[0]["mib"])
    lines = [f"{'structure':<58}" + "".join(f"{p['t_s']:>9.0f}s" for p in probes) + f"{'growth':>9} {'B/kf':>7}"]
    dk = max(probes[-1]["keyframes"] - probes[0]["keyframes"], 1)
    for n in names + ["(sum)", "RSS", "RSS - sum (C++: gtsam, kiss-icp; allocator)"]:
        if n == "(sum)":
            vals = [sum(p["mib"].values()) for p in probes]
        elif n == "RSS":
            vals = [p["rss_mib"] for p in probes]
        elif n.startswith("RSS -"):
            vals = [p["rss_mib"] - sum(p["mib"].values()) for p in probes]
        else:
            vals = [p["mib"].get(n, 0.0) for p in probes]
        g = vals[-1] - vals[0]
        lines.append(f"{n:<58}" + "".join(f"{v:10.2f}" for v in vals) + f"{g:9.2f} {g * MIB / dk:7.0f}")
    for k in probes[0].get("malloc_mib", {}):
        vals = [p["malloc_mib"][k] for p in probes]
        lines.append(f"{'glibc malloc ' + k:<58}" + "".join(f"{v:10.2f}" for v in vals) + f"{vals[-1] - vals[0]:9.2f}")
    lines.append(f"{'keyframes / nodes':<58}" + "".join(f"{p['keyframes']:>5d}/{p['nodes']:<4d}" for p in probes))
    return lines


def main(argv: list[str] | None = None) -> int:
    """Command line: simulate, run, print the tables and write DIR/long_run.json."""
    ap = argparse.ArgumentParser(prog="python -m mmwave_slam.eval.long_run", description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0, help="simulated run length (min)")
    ap.add_argument("--seed", type=int, default=1, help="simulation seed")
    ap.add_argument("--config", default=None, help="SLAM config YAML (default configs/slam.yaml)")
    ap.add_argument("--window", type=float, default=WINDOW_S, help="window of the second table (s)")
    ap.add_argument("--out", required=True, help="output folder (long_run.json)")
    ap.add_argument("--bag", type=Path, default=None,
                    help="stream this recording (an earlier run's long_run.mcap) instead of simulating one")
    ap.add_argument("--probe", type=float, nargs="*", default=(), metavar="S",
                    help="data times (s) to count the bytes per structure at (eval/memory_probe.py)")
    args = ap.parse_args(argv)
    if args.window <= 0:
        print("error: --window must be positive", file=sys.stderr)
        return 2
    try:
        cfg = load_slam_config(args.config)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        if args.bag is not None:
            if not args.bag.is_file():
                raise OSError(f"--bag {args.bag}: no such file")
            bag = args.bag
        else:
            bag = simulate_to_bag(args.minutes, args.seed, out / "long_run.mcap")
        sim_s = time.perf_counter() - t0
    except (ValueError, OSError) as exc:     # ConfigError is a ValueError
        print(f"error: {exc}", file=sys.stderr)
        return 2
    report = {"simulation_wall_s": sim_s, "recording": str(bag), **run_long(open_log(bag), cfg, args.window,
                                                                            probe_at=tuple(args.probe))}
    (out / "long_run.json").write_text(json.dumps(report, indent=1, default=float))
    print(f"{report['duration_s']:.0f} s {report['world']} / {report['robot']} seed {report['seed']}: "
          f"{report['keyframes']} keyframes, {report['nodes']} graph nodes, {report['factors']} factors, "
          f"{report['isam_updates']} iSAM2 updates, loops {report['loops']}, "
          f"pipeline {report['pipeline_wall_s']:.0f} s wall / {report['pipeline_cpu_s']:.0f} s CPU "
          f"(simulation {sim_s:.0f} s)")
    for part in ("quarters", "windows"):
        print(f"-- per {part[:-1]} --")
        print("\n".join(table(report, part)))
    for r in report["windows"]:
        if r.get("reduced_graph"):
            print(f"reduced graph {r['t0_s']:.0f}-{r['t1_s']:.0f} s: " + ", ".join(
                f"{k} {v}" for k, v in sorted(r["reduced_graph"].items())))
    mem = report["memory_mib"]
    print("memory held at the end (MiB of arrays): " + ", ".join(
        f"{k} {v:.1f}" for k, v in mem.items() if k != "counts") + f"; counts {mem['counts']}")
    if report["probes"]:
        print("\n".join(probe_table(report["probes"])))
    print(f"wrote {out / 'long_run.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
