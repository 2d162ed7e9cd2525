"""The ``mmwave-slam`` command line: SLAM with several mmWave radars and CAN wheel encoders.

Each sub-command is one ``add_<name>`` function below that declares its arguments and the
function that runs it; the work itself lives in the stage packages (nothing imports this module).
"""

from __future__ import annotations

import argparse
import sys
from typing import Callable

from mmwave_slam.configs import ConfigError

Sub = "argparse._SubParsersAction[argparse.ArgumentParser]"


# --- sub-commands (one add_* function each; keep them short, call into the stages) -----------

def add_decode_can(sub: Sub) -> None:
    """``decode-can LOGFILE``: decode the wheel-speed frames of a CAN log (.asc, .blf, .log)."""
    parser = sub.add_parser("decode-can", help="decode wheel-encoder frames of a CAN log (.asc/.blf/.log)")
    parser.add_argument("logfile", help="CAN log recorded by python-can, candump or Vector tools")
    parser.add_argument("--robot", default="thesis_3radar", help="robot name in configs/robots or a YAML path")
    parser.add_argument("--json", action="store_true", help="JSON lines instead of text")

    def run(args: argparse.Namespace) -> int:
        from mmwave_slam.configs.robot import load_robot
        from mmwave_slam.io import can_encoders

        robot = load_robot(args.robot)
        encoders = robot.require_encoders("decode-can")
        try:
            result = can_encoders.replay_log(args.logfile, encoders.protocol, robot.drive)
        except can_encoders.CanLogError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        for line in can_encoders.replay_report(result, args.json):
            print(line)
        return 0 if result.events else 1

    parser.set_defaults(func=run)


def add_record_can(sub: Sub) -> None:
    """``record-can OUT``: record the robot's CAN bus to a log, reporting wheel-frame health."""
    parser = sub.add_parser("record-can", help="record the wheel-encoder CAN bus to .asc/.blf/.log")
    parser.add_argument("out", help="log file to write (.asc, .blf or .log)")
    parser.add_argument("--robot", default="thesis_3radar", help="robot name in configs/robots or a YAML path")
    parser.add_argument("--interface", help="python-can interface (default: the robot config's)")
    parser.add_argument("--channel", help="CAN channel (default: the robot config's)")
    parser.add_argument("--duration", type=float, help="seconds to record (default: until Ctrl-C)")
    parser.add_argument("--every", type=float, default=1.0, help="seconds between status lines")

    def run(args: argparse.Namespace) -> int:
        import time

        from mmwave_slam.configs.robot import load_robot
        from mmwave_slam.io import can_encoders as ce

        robot = load_robot(args.robot)
        try:
            bus = ce.open_bus(robot.require_encoders("record-can"), channel=args.channel, interface=args.interface)
        except ce.CanBusError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        try:
            reader = ce.CanReader(bus, robot.encoders.protocol, robot.drive, log_path=args.out)
        except ce.CanLogError as exc:
            bus.shutdown()
            print(f"error: {exc}", file=sys.stderr)
            return 2
        end = time.monotonic() + args.duration if args.duration is not None else float("inf")
        try:
            with reader:
                while time.monotonic() < end and reader.is_alive():
                    time.sleep(max(0.0, min(args.every, end - time.monotonic())))
                    while not reader.queue.empty():
                        reader.queue.get_nowait()
                    st = reader.stats()
                    print(f"{st.status} frames {st.frames} " + " ".join(f"{k} {v}" for k, v in st.counts.items()))
        except KeyboardInterrupt:
            pass
        finally:
            bus.shutdown()
        st = reader.stats()
        if st.error:
            print(f"error: {st.error}", file=sys.stderr)
        print(f"recorded {st.frames} frames to {args.out}")
        return 0 if st.counts["accepted"] and st.status != "bus_error" else 1

    parser.set_defaults(func=run)


def _simulate_to_bag(world_name: str, robot_name: str, duration: float, seed: int, out, route: str = "default",
                     lidar: bool = False, people: int = 0, progress: bool = True):
    """Simulate and record a run; returns (run, robot, world, wall seconds of simulate, of writing)."""
    import time

    from mmwave_slam.configs.robot import load_robot
    from mmwave_slam.io.bags import write_bag
    from mmwave_slam.sim.simulator import simulate
    from mmwave_slam.sim.world import load_world

    robot, world = load_robot(robot_name), load_world(world_name)
    robot.require_encoders("the simulator (it simulates the wheel encoders)")
    t0 = time.perf_counter()
    run = simulate(world, robot, duration, seed, route=route, lidar=lidar, people=people, progress=progress)
    t1 = time.perf_counter()
    meta = {"world": world.name, "seed": seed, "duration_s": duration, "route": route, "source": "simulator"}
    write_bag(out, run.events, robot, meta)
    return run, robot, world, t1 - t0, time.perf_counter() - t1


def add_simulate(sub: Sub) -> None:
    """``simulate``: simulate a robot in a world and record a ROS 2 bag (MCAP)."""
    parser = sub.add_parser("simulate", help="simulate a robot in a world and record a ROS 2 MCAP bag",
                            description="Simulate a robot driving a route of a world (radars, wheel encoders, "
                            "ground truth) and record everything as a ROS 2 bag with MCAP storage.")
    parser.add_argument("--world", default="thesis_corridor", help="world name in configs/worlds or a YAML path")
    parser.add_argument("--robot", default="thesis_3radar", help="robot name in configs/robots or a YAML path")
    parser.add_argument("--duration", type=float, default=120.0, help="simulated seconds (default 120)")
    parser.add_argument("--seed", type=int, default=1, help="random seed (same seed, same recording)")
    parser.add_argument("--route", default="default", help="route of the world to drive")
    parser.add_argument("--lidar", action="store_true", help="also simulate a planar lidar (TurtleBot3 LDS-01)")
    parser.add_argument("--people", type=int, default=0, help="random walkers to add to the world's people")
    parser.add_argument("--plot", help="also draw the run over its world into this PNG")
    parser.add_argument("--out", required=True, help="bag to write (e.g. run.mcap)")

    def run(args: argparse.Namespace) -> int:
        from mmwave_slam.eval.recording import plot_recording, summarize

        sim, robot, world, t_sim, t_write = _simulate_to_bag(args.world, args.robot, args.duration, args.seed,
                                                             args.out, args.route, args.lidar, args.people)
        print(summarize(sim.events, robot).table())
        print(f"simulated {args.duration:.0f} s in {t_sim:.2f} s ({args.duration / t_sim:.0f}x real time), "
              f"wrote {len(sim.events)} events to {args.out} in {t_write:.2f} s")
        if args.plot:
            print(f"plot: {plot_recording(sim.events, robot, world, args.plot)}")
        return 0

    parser.set_defaults(func=run)


def add_demo(sub: Sub) -> None:
    """``demo``: the whole story on the simulated thesis corridor with three radars."""
    parser = sub.add_parser("demo", help="simulate the thesis corridor (3 radars), compare the methods, write out/demo",
                            description="Simulate the thesis corridor with three radars, run dead reckoning, the "
                            "graph pipeline and the particle-filter baseline on it (compare), write the report, maps, "
                            "plots and a rerun recording of the graph run, and print the summary table.")
    parser.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    parser.add_argument("--duration", type=float, default=120.0, help="simulated seconds (default 120)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2, help="parallel runs of compare (default 2)")
    parser.add_argument("--rerun-seconds", type=float, default=60.0,
                        help="data seconds of the graph run recorded to run.rrd (default 60; keeps the demo short)")

    def run(args: argparse.Namespace) -> int:
        import shutil
        import time
        from pathlib import Path

        from mmwave_slam.eval.compare import compare
        from mmwave_slam.eval.compare_report import summary_table
        from mmwave_slam.eval.recording import plot_recording
        from mmwave_slam.eval.run import run_log
        from mmwave_slam.eval.viz import RerunLogger

        t0 = time.perf_counter()
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        bag = out / "thesis_corridor_3radar.mcap"
        for old in (bag, out / "tasks", out / "run"):   # the demo's own outputs of an earlier run
            shutil.rmtree(old) if old.is_dir() else old.unlink(missing_ok=True)
        print(f"[1/3] simulating thesis_corridor, thesis_3radar, {args.duration:g} s ...")
        sim, robot, world, t_sim, _ = _simulate_to_bag("thesis_corridor", "thesis_3radar", args.duration,
                                                       args.seed, bag)
        plot_recording(sim.events, robot, world, out / "recording.png")
        print(f"[2/3] compare: dead reckoning, graph pipeline, baseline ({args.workers} workers) ...")
        scores, ex = compare([str(bag)], out, workers=args.workers)
        print(f"[3/3] graph pipeline again, first {args.rerun_seconds:g} s, with a rerun recording ...")
        viz = RerunLogger(out / "run.rrd", robot, "demo")
        try:
            run_log(bag, out / "run", viz=viz, max_duration=args.rerun_seconds)
        finally:
            viz.close()
        print()
        print(summary_table(scores))
        failed = [r for s in scores for r in s["rows"] if "error" in r]
        print(f"wrote {out}/: report.md, metrics.json, *_trajectories.png, *_maps.png, *_error.png, recording.png, "
              f"run/ (map, trajectories), run.rrd (rerun), tasks/ ({len(ex.ran)} runs) in {time.perf_counter() - t0:.0f} s")
        return 1 if failed else 0

    parser.set_defaults(func=run)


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


def add_decode_uart(sub: Sub) -> None:
    """``decode-uart FILE``: decode a TI mmWave data-port capture (SDK 3.x TLV packets)."""
    parser = sub.add_parser("decode-uart", help="decode a TI mmWave data-port (UART) capture")
    parser.add_argument("file", help="raw bytes of the radar's data port (SDK 3.x out-of-box demo)")
    parser.add_argument("--json", action="store_true", help="one JSON object a frame; summary on stderr")

    def run(args: argparse.Namespace) -> int:
        from pathlib import Path

        from mmwave_slam.io.ti_sensor import load_serial_settings
        from mmwave_slam.io.ti_uart import uart_report

        try:
            data = Path(args.file).read_bytes()
        except OSError as exc:
            print(f"error: cannot read {args.file}: {exc.strerror or exc}", file=sys.stderr)
            return 2
        lines, summary, good = uart_report(data, load_serial_settings().cpu_clock_hz, args.json)
        for line in lines:
            print(line)
        print(summary, file=sys.stderr if args.json else sys.stdout)
        return 0 if good else 1

    parser.set_defaults(func=run)


def add_world(sub: Sub) -> None:
    """``world NAME``: check a simulator world (routes' clearance) and optionally draw it."""
    parser = sub.add_parser("world", help="load a simulator world, report its routes' clearance, draw it",
                            description="Load a world (a name in configs/worlds, a world YAML or a map_server "
                            "YAML), print its size and each route's length and minimum wall clearance.")
    parser.add_argument("world", help="world name in configs/worlds or a YAML path")
    parser.add_argument("--png", help="draw the world and its default route into this PNG")

    def run(args: argparse.Namespace) -> int:
        import numpy as np

        from mmwave_slam.sim.world import load_world, sample_polyline

        world = load_world(args.world)
        xmin, ymin, xmax, ymax = world.bounds
        print(f"{world.name}: {len(world.segments)} wall segments, {xmax - xmin:.1f} m x {ymax - ymin:.1f} m, "
              f"start {np.round(world.start, 3).tolist()}, {len(world.people)} people")
        for name, pts in world.routes.items():
            length = float(np.hypot(*np.diff(pts, axis=0).T).sum())
            clear = float(world.clearance(sample_polyline(pts, world.truth.resolution)).min())
            print(f"  route {name}: {len(pts)} waypoints, {length:.1f} m, min clearance {clear:.2f} m")
        if args.png:
            import matplotlib
            matplotlib.use("Agg")
            import matplotlib.pyplot as plt

            from mmwave_slam.sim.plot import plot_world

            fig, ax = plt.subplots(figsize=(12, 12 * max(ymax - ymin, 1.0) / max(xmax - xmin, 1.0) + 1))
            plot_world(world, ax)
            fig.savefig(args.png, dpi=90, bbox_inches="tight")
            print(f"wrote {args.png}")
        return 0

    parser.set_defaults(func=run)


def add_live(sub: Sub) -> None:
    """``live``: run the robot's radars and CAN encoders live, recording everything to a bag."""
    parser = sub.add_parser("live", help="read the radars (serial) and encoders (CAN) live into a bag",
                            description="Configure every radar, read the radars and the CAN bus, record all "
                            "to DIR/bag (ROS 2 MCAP) and DIR/can.log, with a status line; Ctrl-C/SIGTERM stop.")
    parser.add_argument("--robot", default="thesis_3radar", help="robot name in configs/robots or a YAML path")
    parser.add_argument("--out", required=True, help="output folder (the bag is DIR/bag; must not exist yet)")
    parser.add_argument("--radar", action="append", default=[], metavar="NAME=CLI_PORT,DATA_PORT",
                        help="serial ports of a radar (overrides the robot config; repeat per radar)")
    parser.add_argument("--can-interface", help="python-can interface (default: the robot config's)")
    parser.add_argument("--can-channel", help="CAN channel (default: the robot config's)")
    parser.add_argument("--no-configure", action="store_true", help="radars already run their chirp")
    parser.add_argument("--duration", type=float, help="seconds to run (default: until Ctrl-C / SIGTERM)")
    parser.add_argument("--config", help="SLAM config YAML for the online pipeline (default: the robot's "
                        "`slam_config:` profile, configs/slam.yaml for the radar robots)")
    parser.add_argument("--no-slam", action="store_true", help="only record; do not run the online SLAM pipeline")
    parser.add_argument("--rerun", metavar="FILE.rrd|spawn", help="log radar points, wheels and the SLAM state to rerun")

    def run(args: argparse.Namespace) -> int:
        import time

        import numpy as np

        from mmwave_slam.configs.robot import load_robot
        from mmwave_slam.io.live import LiveError, LiveRunner

        cli_ports, data_ports = {}, {}
        for item in args.radar:
            name, sep, ports = item.partition("=")
            cli, comma, data = ports.rpartition(",")
            if not sep or not name or not data or (not comma and not args.no_configure):
                print(f"error: --radar '{item}': expected NAME=CLI_PORT,DATA_PORT", file=sys.stderr)
                return 2
            data_ports[name] = data
            if cli:
                cli_ports[name] = cli
        robot = load_robot(args.robot)
        pipe = smap = None
        if not args.no_slam:  # the same online pipeline an offline `run` uses, fed as events arrive
            from mmwave_slam.backend.pipeline import SlamPipeline
            from mmwave_slam.eval.slam_config import load_slam_config, profile_path
            from mmwave_slam.mapping.slam_map import SlamMap

            cfg = load_slam_config(args.config or profile_path(robot))
            pipe = SlamPipeline(robot, cfg, np.random.default_rng(cfg.pipeline.seed))
            smap = SlamMap(cfg.mapping).attach(pipe)
        from mmwave_slam.eval.viz import open_logger

        viz = open_logger(args.rerun, robot, "live")
        sink = pipe.process if pipe else None
        if viz is not None:
            if pipe is not None:
                viz.attach(pipe, smap)

            def sink(event, _process=sink):  # the pipeline first, then what it made of the event
                if _process is not None:
                    _process(event)
                viz.event(event)
        start = time.perf_counter()
        try:
            runner = LiveRunner(robot, args.out, sink=sink,
                                cli_ports=cli_ports, data_ports=data_ports,
                                can_interface=args.can_interface, can_channel=args.can_channel,
                                configure=not args.no_configure,
                                pose_fn=(lambda: tuple(pipe.pose) if pipe.pose is not None else None) if pipe else None)
            status = runner.run(args.duration)
        except LiveError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        finally:
            if viz is not None:
                viz.close()
        print(f"recorded {status.recorded} events to {args.out}/bag")
        if pipe is not None and pipe.events:
            from mmwave_slam.eval.run import summary_lines, write_online_outputs

            wall = time.perf_counter() - start
            metrics = write_online_outputs(pipe, smap, robot, cfg, args.out, f"{args.out}/bag", wall, wall)
            print("\n".join(summary_lines(metrics)))
        return 0 if status.recorded else 1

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
                            "graph.g2o, frontend.npz and metrics.json into --out.")
    parser.add_argument("log", help="recording: MCAP / rosbag2 folder / ROS 1 bag / CARMEN .clf/.log(.bz2)")
    parser.add_argument("--robot", help="robot name in configs/robots or a YAML path (default: the log's metadata)")
    parser.add_argument("--config", help="SLAM config YAML (default: the robot's profile, its `slam_config:` key: "
                        "configs/slam.yaml for the radar robots, slam_lidar.yaml for carmen_lidar)")
    parser.add_argument("--topic", action="append", metavar="TOPIC=SENSOR", help="map a topic to a sensor (repeatable)")
    parser.add_argument("--reference", help="ground truth outside the log: TUM file or CARMEN *.gfs.log")
    parser.add_argument("--max-duration", type=float, help="stop after this many seconds of data (a prefix run)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--rerun", metavar="FILE.rrd|spawn", help="log the run to rerun (a .rrd file or a viewer)")
    parser.add_argument("--out", required=True, help="output folder")

    def run(args: argparse.Namespace) -> int:
        from mmwave_slam.eval.run import run_log, summary_lines
        from mmwave_slam.eval.viz import open_logger
        from mmwave_slam.io.logs import LogError, parse_topic_map

        viz = open_logger(args.rerun, None, "run")
        try:
            metrics = run_log(args.log, args.out, args.robot, args.config, parse_topic_map(args.topic),
                              args.reference, not args.no_progress, args.max_duration, viz=viz)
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
        from mmwave_slam.eval.run import summary_lines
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


def add_navigate(sub: Sub) -> None:
    """``navigate --world W --goal X Y ... --out DIR``: closed-loop navigation in the simulator."""
    parser = sub.add_parser("navigate", help="drive the simulated robot to goals with SLAM, A*/Dijkstra and DWA",
                            description="Closed loop in a simulated world: graph SLAM pose and map, costmap, global "
                            "planner, DWA; writes navigation.json, trajectory.tum, ground_truth.tum and map.pgm/yaml/png.")
    parser.add_argument("--world", required=True, help="world name in configs/worlds or a YAML path")
    parser.add_argument("--robot", default="thesis_3radar", help="robot name in configs/robots or a YAML path")
    parser.add_argument("--goal", nargs="+", type=float, action="append", required=True, metavar="X Y [YAW]",
                        help="goal of the footprint centre in the map frame, m (and rad); repeatable, visited in order")
    parser.add_argument("--config", help="planner config YAML (default configs/planner.yaml)")
    parser.add_argument("--slam-config", help="SLAM config YAML (default configs/slam.yaml)")
    parser.add_argument("--seed", type=int, default=0, help="seed of every random draw")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--rerun", metavar="FILE.rrd|spawn", help="log SLAM state, pose and planned path to rerun")

    def run(args: argparse.Namespace) -> int:
        import json
        from pathlib import Path

        from mmwave_slam.eval.viz import open_logger

        from mmwave_slam.backend.pipeline import PipelineSettings
        from mmwave_slam.configs.robot import load_robot
        from mmwave_slam.eval.slam_config import load_slam_config
        from mmwave_slam.eval.trajectory import write_tum
        from mmwave_slam.planner.config import load_planner_config
        from mmwave_slam.planner.navigator import navigate
        from mmwave_slam.sim.config import load_sim_config
        from mmwave_slam.sim.world import load_world

        bad = [g for g in args.goal if len(g) not in (2, 3)]
        if bad:
            print(f"error: each --goal takes X Y or X Y YAW, got {bad}", file=sys.stderr)
            return 2
        slam = load_slam_config(args.slam_config)
        viz = open_logger(args.rerun, None, "navigate")
        try:
            result = navigate(load_world(args.world), load_robot(args.robot), args.goal,
                              load_planner_config(args.config), load_sim_config(), args.seed,
                              PipelineSettings(slam.frontend, slam.backend, slam.pipeline), slam.mapping,
                              progress=True, viz=viz)
        finally:
            if viz is not None:
                viz.close()
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        summary = {"world": args.world, "robot": args.robot, "seed": args.seed, **result.summary()}
        (out / "navigation.json").write_text(json.dumps(summary, indent=2))
        if len(result.times):
            write_tum(out / "trajectory.tum", result.times, result.estimated)
            write_tum(out / "ground_truth.tum", result.times, result.truth)
        if result.slam_map.grid.shape[0]:
            result.slam_map.save(out / "map")
        cpu = summary["dwa_cycle_cpu_ms"]
        print(f"collisions {result.collisions}; DWA cycle CPU p50 {cpu['p50']:.1f} ms, p99 {cpu['p99']:.1f} ms "
              f"(wall p99 {summary['dwa_cycle_ms']['p99']:.1f} ms); wrote {out}/navigation.json, trajectory.tum, map.*")
        return 0 if summary["all_reached"] and result.collisions == 0 else 1

    parser.set_defaults(func=run)

# ---------------------------------------------------------------------------------------------

COMMANDS: list[Callable] = [
    add_demo,
    add_simulate,
    add_decode_can,
    add_record_can,
    add_decode_uart,
    add_world,
    add_live,
    add_optimize,
    add_run,
    add_reoptimize,
    add_baseline,
    add_compare,
    add_bench,
    add_navigate,
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mmwave-slam",
        description="SLAM and navigation for ground robots with several single-chip mmWave radars.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``mmwave-slam`` console script. Returns the process exit code."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
