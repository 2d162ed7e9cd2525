"""Sub-commands that talk to (or decode the bytes of) the robot's hardware: ``decode-can``,
``record-can``, ``decode-uart`` and ``live``.

One ``add_<name>`` function per sub-command (registered in :mod:`mmwave_slam.cli`); each declares its
arguments and the function that runs it, and imports the stage code it calls inside that function.
"""

from __future__ import annotations

import argparse
import sys

Sub = "argparse._SubParsersAction[argparse.ArgumentParser]"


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
            pipe = SlamPipeline(robot, cfg, np.random.default_rng(cfg.pipeline.seed), live=True)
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
            from mmwave_slam.eval.run import write_online_outputs
            from mmwave_slam.eval.run_metrics import summary_lines

            wall = time.perf_counter() - start
            metrics = write_online_outputs(pipe, smap, robot, cfg, args.out, f"{args.out}/bag", wall, wall)
            print("\n".join(summary_lines(metrics)))
        return 0 if status.recorded else 1

    parser.set_defaults(func=run)

