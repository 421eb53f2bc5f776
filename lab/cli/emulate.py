"""`scarab emulate`: serve the emulated robot's servo buses on pseudo-terminals (DESIGN 5.2).

    scarab emulate [--world flat|rough|steps|block] [--seed N] [--faults SPEC] [--bus left|right|all]
                   [--priority N | --no-realtime]

prints one `BUS PATH` line per bus (`left /dev/pts/5`) and serves until SIGINT/SIGTERM. Point
the daemon at the paths: `scarabd --hal dynamixel --port left=/dev/pts/5 --port right=/dev/pts/6`.

The emulator stands in for hardware, which answers on time whatever the host is doing: its
threads take SCHED_FIFO (below the daemon's control loop, 45 by default) when allowed, so a
busy host delays the daemon, not the "servos". Refused (no CAP_SYS_NICE / RLIMIT_RTPRIO), it
runs as a normal process and says so on stderr.
"""
from __future__ import annotations

import argparse
import sys

from scarabd.cliutil import UserError

DEFAULT_PRIORITY = 40  # below the daemon's control loop (45): the servos answer, the loop decides
SWITCH_INTERVAL_S = 0.0005  # GIL hand-off between the pty and physics threads, as in the daemon


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "emulate", help="serve the emulated robot's servo buses on ptys",
        description="Serve the emulated SCARAB (MuJoCo world in real time, AX-12A firmware per servo) "
                    "on one pseudo-terminal per servo bus; prints 'BUS PATH' lines, serves until Ctrl-C.")
    # Values are checked in the handler, not by argparse, so a bad one is a single line.
    p.add_argument("--world", default="flat", help="flat | rough | steps | block (default flat)")
    p.add_argument("--seed", default="0", help="terrain seed (rough), integer")
    p.add_argument("--faults", default="", help="fault spec, e.g. drop=0.01,corrupt=0.01,missing=7,brownout@2.0")
    p.add_argument("--bus", default="all", help="left | right | all (default all)")
    p.add_argument("--priority", type=int, default=DEFAULT_PRIORITY,
                   help=f"SCHED_FIFO priority of the emulator's threads, 1-98 (default {DEFAULT_PRIORITY})")
    p.add_argument("--no-realtime", action="store_true", help="run as a normal process")
    p.set_defaults(func=run)


def parse_args(args: argparse.Namespace):
    """(world, seed, faults, buses) from the parsed options; UserError naming a bad one."""
    from hal.emulator.emulate import WORLD_NAMES
    from hal.emulator.faults import FaultSpecError, parse_faults

    if args.world not in WORLD_NAMES:
        raise UserError(f"--world: unknown world {args.world!r}; choose one of {', '.join(WORLD_NAMES)}")
    try:
        seed = int(args.seed)
    except ValueError:
        raise UserError(f"--seed: expected an integer, got {args.seed!r}") from None
    try:
        faults = parse_faults(args.faults)
    except FaultSpecError as exc:
        raise UserError(f"--faults: {exc}") from None
    if not 1 <= args.priority <= 98:
        raise UserError(f"--priority: expected 1-98, got {args.priority}")
    return args.world, seed, faults, None if args.bus == "all" else [args.bus]


def take_realtime(priority: int) -> None:
    """SCHED_FIFO for the calling thread before the serving threads start: they inherit it."""
    from scarabd.clock import make_realtime

    sys.setswitchinterval(SWITCH_INTERVAL_S)
    rt = make_realtime(True, priority)
    if not rt.fifo:
        print(f"emulate: running without real-time priority ({rt.reason}); on a busy host the "
              "servos may answer late", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    from gait.robot import load_robot
    from hal.emulator.emulate import EmulatedRobot, serve
    from hal.emulator.faults import FaultSpecError
    from hal.emulator.world_backend import bus_joints

    world, seed, faults, buses = parse_args(args)
    robot = load_robot()
    names = list(bus_joints(robot))
    if buses is not None and buses[0] not in names:
        raise UserError(f"--bus: unknown bus {buses[0]!r}; choose one of {', '.join(names + ['all'])}")
    try:
        emulated = EmulatedRobot(robot, world=world, seed=seed, faults=faults, buses=buses)
    except FaultSpecError as exc:
        raise UserError(f"--faults: {exc}") from None
    if not args.no_realtime:
        take_realtime(args.priority)
    return serve(emulated)
