"""Sub-commands around the simulator: ``simulate``, ``demo``, ``world`` and ``navigate``.

One ``add_<name>`` function per sub-command (registered in :mod:`mmwave_slam.cli`); each declares its
arguments and the function that runs it, and imports the stage code it calls inside that function.
"""

from __future__ import annotations

import argparse
import sys

Sub = "argparse._SubParsersAction[argparse.ArgumentParser]"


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

