"""`scarab collect`: generate a dataset in the world on the block, or of the robot walking (scarab-log v1).

  scarab collect --leg LF --targets 1000 --step 0.4mm [--density 3/cm | --random-density]
                 [--effect payload:tibia:+0.031 ...] [--seed N] [--reality FAMILY#N] -o FILE [--json PATH]
  scarab collect --dataset NAME -o FILE          a dataset of the seed's catalogue (--list)
  scarab collect --walk METRES [--terrain flat|steps|rough] [--gait G] [--seed N] -o FILE
                                                 the robot walking in the world: every leg, contact ground truth

Bad input is a UserError (one line, exit 2); the output is written once the dataset is complete.
"""
from __future__ import annotations

import time

from lab.cli.inputs import check_output
from scarabd.cliutil import Progress, UserError, write_json_atomic

COLLECT_SCHEMA = "scarab-collect/1"
WALK_TERRAINS = ("flat", "steps", "rough")
MAX_WALK_M = 50.0


def register(sub) -> None:
    c = sub.add_parser("collect", help="generate a dataset in the world on the block, or walking (scarab-log v1)")
    c.add_argument("--dataset", metavar="NAME", help="a dataset of the seed's catalogue (see --list)")
    c.add_argument("--list", action="store_true", help="list the catalogue's dataset names and exit")
    c.add_argument("--walk", type=float, metavar="METRES",
                   help="instead of the block: the robot walks this far along +x in the world with the adaptive "
                        "gait; the log holds every leg (stance and swing) with its contact ground truth")
    c.add_argument("--terrain", choices=WALK_TERRAINS, help="--walk: the ground (default flat)")
    c.add_argument("--gait", help="--walk: the gait pattern (default tripod)")
    c.add_argument("--leg", help="the leg on the block (default LF)")
    c.add_argument("--targets", type=int, default=None, help="random foot targets (default 1000)")
    c.add_argument("--step", metavar="LEN", help="Cartesian interpolation step, e.g. 0.4mm (the default)")
    c.add_argument("--density", metavar="N/cm", help="interpolation density, e.g. 3/cm")
    c.add_argument("--random-density", action="store_true", help="a random 1-10 points per cm per segment")
    c.add_argument("--rest-probability", type=float, default=None,
                   help="chance of resting 10-50 ticks at a target (default 0.25)")
    c.add_argument("--effect", action="append", default=[], help="leg modification, e.g. payload:tibia:+0.031")
    c.add_argument("--seed", type=int, default=0, help="target seed; --walk: the terrain's seed")
    c.add_argument("--reality", metavar="FAMILY[#N]",
                   help="make the log in a generated test reality instead of our world (scarab realities list)")
    c.add_argument("-o", "--output", metavar="FILE")
    c.add_argument("--json", metavar="PATH", help="write a scarab-collect/1 summary")
    c.set_defaults(func=cmd_collect)


def _collect_spec(args):
    from lab.datasets import DatasetSpec, catalogue
    from gait.collection import Interpolation

    if args.dataset:
        cat = catalogue()
        if args.dataset not in cat:
            raise UserError(f"--dataset: unknown dataset {args.dataset!r}; see 'scarab collect --list'")
        return cat[args.dataset]
    chosen = [o for o, v in (("--step", args.step), ("--density", args.density),
                             ("--random-density", args.random_density)) if v]
    if len(chosen) > 1:
        raise UserError(f"give one of --step, --density, --random-density (got {', '.join(chosen)})")
    interp = "random" if args.random_density else args.density or args.step or "0.4mm"
    try:
        Interpolation.parse(interp)
    except ValueError as exc:
        raise UserError(f"{chosen[0] if chosen else '--step'}: {exc}") from None
    targets = 1000 if args.targets is None else args.targets
    if not 1 <= targets <= 1_000_000:
        raise UserError(f"--targets must be 1 to 1000000, got {targets}")
    extra = {} if args.rest_probability is None else {"rest_probability": args.rest_probability}
    try:
        return DatasetSpec("custom", leg=args.leg or "LF", targets=targets, interp=interp,
                           effects=tuple(args.effect), seed=args.seed, **extra)
    except ValueError as exc:
        raise UserError(str(exc).replace("dataset custom: ", "")) from None


def cmd_collect(args) -> int:
    from lab.datasets import catalogue, collect, write_dataset
    from gait.robot import load_robot

    if args.list:
        for name, spec in catalogue().items():
            print(f"{name:14s} {spec.description}")
        return 0
    if not args.output:
        raise UserError("-o FILE is required")
    if args.walk is not None:
        return _collect_walk(args)
    for name, given in (("--terrain", args.terrain), ("--gait", args.gait)):
        if given is not None:
            raise UserError(f"{name} applies to --walk only")
    spec = _collect_spec(args)
    check_output(args.output, "-o")
    check_output(args.json, "--json")
    robot = load_robot()
    reality = _reality(args)
    if reality is not None:
        import dataclasses

        robot, spec = reality.robot, dataclasses.replace(spec, variant=reality.variant)
    progress = Progress(f"collect {spec.name}")
    wall0 = time.perf_counter()
    log = collect(spec, robot, progress=progress)
    if args.reality:
        log.meta["reality"] = reality.name  # for people; no tool reads it
    progress.done()
    wall = time.perf_counter() - wall0
    write_dataset(args.output, log)
    contact_rows = int(log.contact.sum())
    print(f"collected {len(log)} rows of {spec.leg} ({len(log) * log.period:.0f} s at 100 Hz), "
          f"{contact_rows} with contact, in {wall:.1f} s -> {args.output}")
    if args.json:
        write_json_atomic(args.json, {
            "schema": COLLECT_SCHEMA, "output": str(args.output), "dataset": spec.name, "leg": spec.leg,
            "rows": len(log), "contact_rows": contact_rows, "meta": log.meta, "data_sha256": log.sha256(),
            "sim_seconds": len(log) * log.period, "wall_seconds": wall,
        })
    return 0


def _reality(args):
    """The test reality `--reality` names, or None (our world); a bad name is a UserError."""
    if not args.reality:
        return None
    from lab.realities.families import parse_realities

    try:
        (reality,) = parse_realities([args.reality])
    except ValueError as exc:
        raise UserError(f"--reality: {exc}") from None
    return reality


def _collect_walk(args) -> int:
    """--walk: the all-leg log of the robot walking in the world (lab.experiments.walking_trials)."""
    from estimator.registry import make_estimator
    from gait.patterns import GAIT_NAMES
    from gait.robot import load_robot
    from lab.datasets import parse_effects, write_dataset
    from lab.experiments.walking_trials import WalkFailed, walk_log

    given = [o for o, v in (("--dataset", args.dataset), ("--leg", args.leg), ("--targets", args.targets),
                            ("--step", args.step), ("--density", args.density),
                            ("--random-density", args.random_density),
                            ("--rest-probability", args.rest_probability)) if v not in (None, False)]
    if given:
        raise UserError(f"--walk records every leg walking; {given[0]} is for the block")
    if not 0 < args.walk <= MAX_WALK_M:
        raise UserError(f"--walk must be more than 0 and at most {MAX_WALK_M:g} m, got {args.walk:g}")
    gait = args.gait or "tripod"
    if gait not in GAIT_NAMES:
        raise UserError(f"--gait: unknown gait {gait!r}; gaits are {', '.join(GAIT_NAMES)}")
    terrain = args.terrain or "flat"
    check_output(args.output, "-o")
    check_output(args.json, "--json")
    robot = load_robot()
    try:
        effects = parse_effects(args.effect, robot)
    except ValueError as exc:
        raise UserError(f"--effect: {exc}") from None
    reality = _reality(args)
    world_robot, variant = (None, None) if reality is None else (reality.robot, reality.variant)
    progress = Progress(f"walk {args.walk:g} m ({terrain})")
    wall0 = time.perf_counter()
    try:
        log = walk_log(robot, make_estimator("recommended", robot), distance=args.walk, terrain=terrain,
                       seed=args.seed, gait=gait, effects=effects, world_robot=world_robot, variant=variant,
                       progress=progress)
    except WalkFailed as exc:
        raise UserError(f"--walk {args.walk:g}: {exc}; nothing written") from None
    finally:
        progress.done()
    if args.reality:
        log.meta["reality"] = reality.name  # for people; no tool reads it
    if effects:
        log.meta["effects"] = ";".join(args.effect)
    wall = time.perf_counter() - wall0
    write_dataset(args.output, log)
    ticks = len(log) // 6
    contact_rows = int(log.contact.sum())
    print(f"walked {float(log.meta['walk_m']):.2f} m ({terrain}, {gait}): {ticks} ticks x 6 legs "
          f"({ticks * log.period:.0f} s at 100 Hz), {contact_rows} rows with contact, in {wall:.1f} s -> {args.output}")
    if args.json:
        write_json_atomic(args.json, {
            "schema": COLLECT_SCHEMA, "output": str(args.output), "dataset": "walk", "leg": None,
            "legs": list(log.legs()), "rows": len(log), "contact_rows": contact_rows, "meta": log.meta,
            "data_sha256": log.sha256(), "sim_seconds": ticks * log.period, "wall_seconds": wall,
        })
    return 0
