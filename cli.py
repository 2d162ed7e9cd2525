"""The ``mmwave-slam`` command line: SLAM with several mmWave radars and CAN wheel encoders.

Each sub-command is one ``add_<name>`` function (in cli_hardware.py, cli_sim.py, cli_eval.py) that
declares its arguments and the function that runs it; the work itself lives in the stage packages.
This module registers them (``COMMANDS``) and holds the entry point.
"""

from __future__ import annotations

import argparse
import sys
from typing import Callable

from mmwave_slam.cli_eval import add_baseline, add_bench, add_compare, add_optimize, add_reoptimize, add_run
from mmwave_slam.cli_hardware import add_decode_can, add_decode_uart, add_live, add_record_can
from mmwave_slam.cli_sim import add_demo, add_navigate, add_simulate, add_world
from mmwave_slam.configs import ConfigError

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
