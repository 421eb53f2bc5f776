"""`scarab export`: the robot description as a model file for other tools.

  scarab export urdf [--robot TOML] -o scarab.urdf
  scarab export mjcf [--robot TOML] [--terrain flat|steps|rough] [--seed N] [--block] -o scarab.xml

urdf: `gait.urdf.robot_urdf` (links and joints of `gait.link_frames`, joint values in the DESIGN
section 4 convention; docs/design/urdf.md). mjcf: the MuJoCo world's own model
(`hal.emulator.world.World(...).mjcf`, compiled once here so a bad one never gets written),
with its terrain, the servos' joint parameters and motor actuators. `-o -` writes to stdout.
Bad input (a robot file that does not load, an output that cannot be written) is a UserError:
one line, exit 2. The file is written through a temporary file and a rename.
"""
from __future__ import annotations

import sys

from scarabd.cliutil import UserError, check_output_path, write_text_atomic

TARGETS = ("urdf", "mjcf")
TERRAINS = ("flat", "steps", "rough")


def register(sub) -> None:
    p = sub.add_parser(
        "export", help="write the robot description as a URDF or as the world's MJCF",
        description="Write the robot description as a model file: 'urdf' (gait.urdf, joint values in the "
                    "DESIGN 4 convention) or 'mjcf' (the MuJoCo world the emulator simulates).\n"
                    "  scarab export urdf -o scarab.urdf\n"
                    "  scarab export mjcf --terrain rough --seed 3 -o scarab.xml")
    p.add_argument("target", choices=TARGETS, help="urdf: the URDF; mjcf: the MuJoCo world's model")
    p.add_argument("--robot", metavar="TOML", help="robot description (default: the shipped SCARAB description)")
    p.add_argument("--terrain", choices=TERRAINS, default="flat", help="mjcf only: the world's terrain")
    p.add_argument("--seed", type=int, default=0, help="mjcf only: terrain seed (rough)")
    p.add_argument("--block", action="store_true", help="mjcf only: the trunk fixed on the bench block")
    p.add_argument("-o", "--output", metavar="FILE", required=True, help="where to write it; - for stdout")
    p.set_defaults(func=cmd_export)


def _robot(path: str | None):
    from gait.robot import load_robot

    try:
        return load_robot(path)
    except ValueError as exc:  # RobotConfigError: unreadable, not TOML, or a bad key
        raise UserError(f"--robot: {_one_line(exc)}") from None


def _one_line(exc: Exception) -> str:
    return " ".join(str(exc).split())


def export_text(target: str, robot, terrain: str = "flat", seed: int = 0, block: bool = False) -> str:
    """The exported document of `target` (urdf | mjcf) for `robot`."""
    if target == "urdf":
        from gait.urdf import robot_urdf

        return robot_urdf(robot)
    if target == "mjcf":
        from hal.emulator.terrain import parse_terrain
        from hal.emulator.world import World

        return World(robot, terrain=parse_terrain(terrain, seed), block=block).mjcf
    raise UserError(f"unknown export target {target!r}; choose one of {', '.join(TARGETS)}")


def cmd_export(args) -> int:
    to_stdout = args.output == "-"
    if not to_stdout:
        check_output_path(args.output)
    if args.target != "mjcf":
        given = [o for o, v in (("--terrain", args.terrain != "flat"), ("--seed", args.seed != 0),
                                ("--block", args.block)) if v]
        if given:
            raise UserError(f"{', '.join(given)}: only for 'export mjcf'")
    if args.seed < 0:
        raise UserError(f"--seed must be >= 0, got {args.seed}")
    robot = _robot(args.robot)
    text = export_text(args.target, robot, terrain=args.terrain, seed=args.seed, block=args.block)
    if to_stdout:
        sys.stdout.write(text)
        return 0
    try:
        write_text_atomic(args.output, text)
    except OSError as exc:
        raise UserError(f"{args.output}: cannot write: {exc.strerror or exc}") from None
    print(f"{args.target}: {robot.name} -> {args.output} ({len(text.encode())} bytes)", file=sys.stderr)
    return 0
