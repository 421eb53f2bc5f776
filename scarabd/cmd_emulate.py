"""`scarab emulate`: serve the emulated robot's servo buses on pseudo-terminals (DESIGN 5.2).

    scarab emulate [--world flat|rough|steps|block] [--seed N] [--faults SPEC] [--bus left|right|all]

prints one `BUS PATH` line per bus (`left /dev/pts/5`) and serves until SIGINT/SIGTERM. Point
the daemon at the paths: `scarabd --hal dynamixel --port left=/dev/pts/5 --port right=/dev/pts/6`.
"""
from __future__ import annotations

import argparse

from scarabd.cliutil import UserError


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
    return args.world, seed, faults, None if args.bus == "all" else [args.bus]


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
    return serve(emulated)
