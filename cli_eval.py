"""Sub-commands that process logs and graphs: ``run``, ``reoptimize``, ``optimize``, ``baseline``,
``compare`` and ``bench``.

One ``add_<name>`` function per sub-command (registered in :mod:`mmwave_slam.cli`); each declares its
arguments and the function that runs it, and imports the stage code it calls inside that function.
"""

from __future__ import annotations

import argparse
import sys

Sub = "argparse._SubParsersAction[argparse.ArgumentParser]"


def add_compare(sub: Sub) -> None:
    """``compare LOG [LOG ...] --out DIR``: dead reckoning vs graph pipeline vs baseline."""
    parser = sub.add_parser("compare", help="dead reckoning, graph pipeline and baseline on logs, side by side",
                            description="Run dead reckoning, the graph pipeline and the particle-filter baseline on "
                            "each log (and the graph pipeline once per --sweep point) in parallel; write report.md, "
                            "metrics.json and PNGs into --out. Finished runs in DIR/tasks are reused (resume).")
    parser.add_argument("logs", nargs="*", metavar="LOG", help="bags / MCAP files / CARMEN logs")
    parser.add_argument("--robot", help="robot name or YAML path (default: each log's)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--sweep", action="append", metavar="KEY=V1,V2,...",
                        help="slam.yaml key to sweep, e.g. frontend.icp.kernel=0.3,0.5 (repeatable: all combinations)")
    parser.add_argument("--workers", type=int, default=2, help="local worker processes (default 2)")
    parser.add_argument("--cluster", metavar="ADDRESS", help="Dask distributed scheduler (needs 'distributed')")
    parser.add_argument("--max-duration", type=float, help="use only the first S seconds of each log (a prefix)")
    parser.add_argument("--report-only", action="store_true", help="re-score and re-write the report from DIR/tasks")
    parser.add_argument("--no-progress", action="store_true")

    def run(args: argparse.Namespace) -> int:
        from mmwave_slam.eval.compare import compare, report_only
        from mmwave_slam.eval.compare_report import summary_table

        if args.report_only:
            print(summary_table(report_only(args.out)))
            return 0
        if not args.logs:
            print("error: give at least one LOG (or --report-only)", file=sys.stderr)
            return 2
        scores, ex = compare(args.logs, args.out, args.robot, args.sweep, args.workers, args.cluster,
                             args.max_duration, not args.no_progress)
        print(summary_table(scores))
        print(f"{len(ex.ran)} runs now, {len(ex.reused)} reused; wrote {args.out}/report.md, metrics.json, PNGs")
        return 1 if any("error" in r for s in scores for r in s["rows"]) else 0

    parser.set_defaults(func=run)


def add_bench(sub: Sub) -> None:
    """``bench``: latency, real-time factor and memory of both SLAM methods on simulated logs."""
    parser = sub.add_parser("bench", help="benchmark the graph pipeline and the baseline on simulated logs",
                            description="Simulate the thesis corridor at growing lengths (3 radars) and radar counts, "
                            "run both methods one at a time (fresh process each) and print per-stage latency, "
                            "real-time factor, iSAM2 time and peak RSS.")
    parser.add_argument("--minutes", type=float, default=2.0, help="longest simulated run, minutes (default 2)")
    parser.add_argument("--radars", default="1,3,4", help="radar counts to compare (default 1,3,4)")
    parser.add_argument("--out", default="out/bench", help="output folder (logs/, tasks/, bench.md, bench.json)")
    parser.add_argument("--no-progress", action="store_true")

    def run(args: argparse.Namespace) -> int:
        from mmwave_slam.eval.bench import bench, table

        try:
            radars = tuple(int(n) for n in args.radars.split(","))
        except ValueError:
            print(f"error: --radars '{args.radars}': expected numbers like 1,3,4", file=sys.stderr)
            return 2
        try:
            rows = bench(args.out, args.minutes, radars, not args.no_progress)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print("\n".join(table(rows)))
        print(f"wrote {args.out}/bench.md, bench.json")
        return 1 if any(r.get("error") for r in rows) else 0

    parser.set_defaults(func=run)


def add_optimize(sub: Sub) -> None:
    """``optimize GRAPH.g2o --out DIR``: batch-optimize a 2-D pose graph with gtsam."""
    parser = sub.add_parser("optimize", help="batch-optimize a 2-D g2o pose graph (gtsam LM / GN / dogleg)")
    parser.add_argument("graph", help="g2o file with VERTEX_SE2 / EDGE_SE2 records")
    parser.add_argument("--out", required=True, help="folder for optimized.g2o and optimize.json")
    parser.add_argument("--method", choices=["lm", "gn", "dogleg"], help="optimizer (default: configs/slam.yaml)")
    parser.add_argument("--init", choices=["file", "chordal", "spanning_tree"],
                        help="initial values: the file's, gtsam LAGO, or an odometry spanning tree")
    parser.add_argument("--config", help="SLAM config YAML (default configs/slam.yaml; uses its backend section)")

    def run(args: argparse.Namespace) -> int:
        from mmwave_slam.backend.config import load_backend_config
        from mmwave_slam.backend.g2o import G2oError
        from mmwave_slam.backend.optimize import OptimizeError, optimize_file

        cfg = load_backend_config(args.config).optimize
        try:
            r = optimize_file(args.graph, args.out, args.method, args.init, cfg)
        except (G2oError, OptimizeError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        print(f"{r.vertices} poses, {r.edges} edges: chi2 {r.initial_chi2:.6g} -> {r.final_chi2:.10g}, "
              f"SE-Sync cost {r.final_sesync_cost:.6g}, {r.iterations} iterations of {r.method} "
              f"from '{r.init}' in {r.seconds:.3f} s; wrote {args.out}/optimized.g2o, optimize.json")
        return 0

    parser.set_defaults(func=run)


def add_run(sub: Sub) -> None:
    """``run LOG --out DIR``: SLAM over a log, writing the output contract (docs/pipeline.md)."""
    parser = sub.add_parser("run", help="run SLAM over a log and write trajectories, map, graph and metrics",
                            description="Run the SLAM pipeline over a bag, MCAP file or CARMEN log and write "
                            "trajectory.tum, trajectory_scans.tum, odometry.tum, ground_truth.tum, map.pgm/yaml/png, "
                            "graph.g2o (+ graph_factors.txt), frontend.npz and metrics.json into --out.")
    parser.add_argument("log", help="recording: MCAP / rosbag2 folder / ROS 1 bag / CARMEN .clf/.log(.bz2)")
    parser.add_argument("--robot", help="robot name in configs/robots or a YAML path (default: the log's metadata)")
    parser.add_argument("--config", help="SLAM config YAML (default: the robot's profile, its `slam_config:` key: "
                        "configs/slam.yaml for the radar robots, slam_lidar.yaml for carmen_lidar)")
    parser.add_argument("--topic", action="append", metavar="TOPIC=SENSOR", help="map a topic to a sensor (repeatable)")
    parser.add_argument("--reference", help="ground truth outside the log: TUM file or CARMEN *.gfs.log")
    parser.add_argument("--max-duration", type=float, help="stop after this many seconds of data (a prefix run)")
    parser.add_argument("--pace", type=float, metavar="X", help="replay at X times real time (1 = as recorded, as a live "
                        "run sees the data: latencies then include no waiting behind a replay that runs ahead of time, and "
                        "the keyframe work runs on the worker thread as live (pipeline.keyframe_worker: auto); "
                        "default: as fast as possible, keyframe work inline)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--rerun", metavar="FILE.rrd|spawn", help="log the run to rerun (a .rrd file or a viewer)")
    parser.add_argument("--out", required=True, help="output folder")

    def run(args: argparse.Namespace) -> int:
        from mmwave_slam.eval.run import run_log
        from mmwave_slam.eval.run_metrics import summary_lines
        from mmwave_slam.eval.viz import open_logger
        from mmwave_slam.io.logs import LogError, parse_topic_map

        viz = open_logger(args.rerun, None, "run")
        try:
            metrics = run_log(args.log, args.out, args.robot, args.config, parse_topic_map(args.topic),
                              args.reference, not args.no_progress, args.max_duration, viz=viz,
                              pace=args.pace)
        except LogError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        finally:
            if viz is not None:
                viz.close()
        print("\n".join(summary_lines(metrics)))
        print(f"wrote {args.out}/: {', '.join(metrics['files'])}")
        return 1 if metrics["damage"] or not metrics["keyframes"] else 0

    parser.set_defaults(func=run)


def add_reoptimize(sub: Sub) -> None:
    """``reoptimize DIR --config NEW.yaml``: rebuild a run's graph with new backend parameters."""
    parser = sub.add_parser("reoptimize", help="rebuild the graph of an earlier run with new backend parameters",
                            description="Replay the keyframe candidates saved in DIR/frontend.npz into a new "
                            "backend (keyframes, graph, loop closure); re-runs the frontend only if its config changed.")
    parser.add_argument("run_dir", help="folder written by 'run'")
    parser.add_argument("--config", required=True, help="the new SLAM config YAML")
    parser.add_argument("--robot", help="robot (default: the one of the run)")
    parser.add_argument("--out", help="output folder (default: overwrite RUN_DIR)")

    def run(args: argparse.Namespace) -> int:
        from mmwave_slam.eval.reoptimize import reoptimize
        from mmwave_slam.eval.run_metrics import summary_lines
        from mmwave_slam.io.logs import LogError

        try:
            metrics = reoptimize(args.run_dir, args.config, args.out, args.robot)
        except LogError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(f"frontend {metrics['reoptimize']['frontend']} from {args.run_dir}")
        print("\n".join(summary_lines(metrics)))
        return 0 if metrics["keyframes"] else 1

    parser.set_defaults(func=run)


def add_baseline(sub: Sub) -> None:
    """``baseline LOG --out DIR``: the gmapping-style particle-filter baseline on a log."""
    parser = sub.add_parser("baseline", help="gmapping-style particle-filter SLAM on a log (the thesis baseline)")
    parser.add_argument("log", help="CARMEN log (.clf/.log[.bz2|.gz]) or bag / recording with radars and wheels")
    parser.add_argument("--robot", help="robot name in configs/robots or a YAML path (default: the log's)")
    parser.add_argument("--config", help="baseline config YAML (default: the --profile's)")
    parser.add_argument("--profile", choices=("thesis", "tuned"), default="thesis",
                        help="thesis: configs/baseline.yaml (the thesis's gmapping, matcher never accepted); "
                             "tuned: configs/baseline_tuned_lidar.yaml or _radar.yaml by the log's sensor")
    parser.add_argument("--out", required=True, help="output folder (trajectory.tum, map.*, metrics.json, ...)")
    parser.add_argument("--particles", type=int, help="number of particles (default: the config's)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. gmapping.minimum_score=0 (repeatable)")
    parser.add_argument("--max-scans", type=int, help="process only the first N scans")
    parser.add_argument("--ground-truth", help="reference poses: a TUM file or a gfs log (intel.gfs.log)")
    parser.add_argument("--slam-config", help="SLAM config for the radar merger and wheel kinematics")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--rerun", metavar="FILE.rrd|spawn", help="log particles, best pose and beams to rerun")

    def run(args: argparse.Namespace) -> int:
        from mmwave_slam.baseline.config import load_baseline_config, profile_path
        from mmwave_slam.baseline.run import run_baseline, summary, uses_laser
        from mmwave_slam.eval.viz import open_logger
        from mmwave_slam.io.logs import LogError, open_log

        if args.particles is not None and args.particles < 1:
            print(f"error: --particles must be >= 1, got {args.particles}", file=sys.stderr)
            return 2
        viz = open_logger(args.rerun, None, "baseline")
        try:
            log = open_log(args.log, args.robot, recover=True)
            cfg = load_baseline_config(args.config or profile_path(args.profile, uses_laser(log)), args.set)
            metrics = run_baseline(log, cfg, args.out, args.particles, args.max_scans, args.ground_truth,
                                   progress=not args.no_progress, slam_config=args.slam_config, viz=viz)
        except (LogError, OSError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        finally:
            if viz is not None:
                viz.close()
        for line in summary(metrics):
            print(line)
        print(f"wrote {args.out}/trajectory.tum, odometry.tum, map.pgm/.yaml/.png, metrics.json")
        return 0

    parser.set_defaults(func=run)

