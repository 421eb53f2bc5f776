"""`scarab`: the offline toolbox, one subcommand per job (docs/architecture.md, the entry points)."""
from __future__ import annotations

import argparse
import json
import sys

from scarabd.cliutil import (DefaultsArgumentParser, Progress, UserError, check_output_path, write_json_atomic,
                             write_text_atomic)


def _cmd_walk(args) -> int:
    from lab.lockstep_walk import WalkConfig, run_walk
    from hal.emulator.effects import parse_effect

    check_output_path(args.json)
    if args.distance <= 0 or args.distance > 50:
        raise UserError(f"--distance must be in (0, 50] m, got {args.distance}")
    try:
        effects = tuple(parse_effect(s) for s in args.effect)
    except ValueError as exc:
        raise UserError(f"--effect: {exc}") from None
    from estimator.registry import EstimatorSpecError, make_estimator
    from gait.robot import load_robot
    from estimator.model_store import ModelFormatError

    robot = load_robot()
    try:
        estimator = make_estimator(args.estimator, robot)
    except (EstimatorSpecError, ModelFormatError, OSError) as exc:
        raise UserError(f"--estimator: {exc}") from None
    cfg = WalkConfig(
        terrain=args.terrain, gait=args.gait, mode=args.mode, swing=args.swing,
        distance=args.distance, seed=args.seed, speed=args.speed, effects=effects,
    )
    progress = Progress(f"walk {args.terrain}/{args.gait}/{args.mode}")
    result = run_walk(cfg, robot=robot, estimator=estimator, progress=progress)
    progress.done()
    td = result["touchdowns"]
    recall = "n/a" if td["recall"] is None else f"{100 * td['recall']:.1f} %"
    print(
        f"{result['gait']} {result['mode']} on {result['terrain']}: walked {result['distance_m']:.2f} m "
        f"in {result['walk_time_s']:.1f} s ({100 * result['mean_speed_m_s']:.1f} cm/s), "
        f"{'FELL: ' + result['fall'] if result['fell'] else 'no fall'}\n"
        f"  touchdowns {td['touchdowns']}, detected within {td['detected_within']} ticks {recall}, "
        f"late {td['late']}, missed {td['missed']}, premature {td['premature']}\n"
        f"  trunk tilt mean {result['tilt_rad']['mean']:.3f} rad, max {result['tilt_rad']['max']:.3f} rad; "
        f"real-time factor {result['real_time_factor']:.1f}x"
    )
    if args.json:
        write_json_atomic(args.json, result)
    return 0 if result["reached"] else 1


def _require_range(option: str, value: float, lo: float, hi: float, value_format: str = "") -> None:
    """UserError "OPTION must be in [LO, HI], got VALUE" unless lo <= value <= hi."""
    if not lo <= value <= hi:
        raise UserError(f"{option} must be in [{lo:g}, {hi:g}], got {value:{value_format}}")


def _cmd_bench(args) -> int:
    if args.pairs is None:  # loop and view: runs (3, the fewest the loop's verdict counts); engines: effect pairs
        args.pairs = 2 if args.what == "engines" else 3
    if args.what == "world":
        from hal.emulator.bench import bench_world
        from hal.emulator.terrain import parse_terrain

        check_output_path(args.json)
        _require_range("--seconds", args.seconds, 1.0, 600.0)
        per_terrain = {}
        for name in ("flat", "rough"):
            per_terrain[name] = bench_world(seconds=args.seconds, terrain=parse_terrain(name, 0))
            r = per_terrain[name]
            print(f"world on {name}: real-time factor {r['real_time_factor']:.1f}x "
                  f"(median of {len(r['runs'])} runs of {args.seconds:g} s)")
        result = {
            "schema": "scarab-bench-world/1",
            "real_time_factor": min(r["real_time_factor"] for r in per_terrain.values()),
            "terrains": per_terrain,
            "machine": per_terrain["flat"].get("machine"),
        }
    elif args.what == "loop" and args.from_json:
        from lab.bench.loop import markdown_table

        try:
            with open(args.from_json) as f:
                earlier = json.load(f)
            if not isinstance(earlier, dict) or earlier.get("schema") != "scarab-bench-loop/2":
                raise ValueError("its schema is not scarab-bench-loop/2")
            table = markdown_table(earlier)
        except OSError as exc:
            raise UserError(f"--from-json {args.from_json}: {exc.strerror or exc}") from None
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise UserError(f"--from-json {args.from_json}: not a bench loop result: {exc}") from None
        print(table, end="")
        return 0
    elif args.what == "loop":
        from lab.bench.loop import CONFIGS, MIN_PAIRS, default_floor_seconds, format_row, markdown_table, run_all

        check_output_path(args.json)
        _require_range("--seconds", args.seconds, 5.0, 3600.0)
        _require_range("--pairs", args.pairs, 1, 20)
        if args.floor_seconds is not None:
            _require_range("--floor-seconds", args.floor_seconds, 1.0, 600.0)
        configs, emulators = tuple(args.config or CONFIGS), tuple(args.emulator or ("own",))
        floor_s = default_floor_seconds(args.seconds) if args.floor_seconds is None else args.floor_seconds
        total_min = len(configs) * len(emulators) * (args.pairs * (args.seconds + 8.0) + (args.pairs + 1) * floor_s) / 60.0
        print(f"bench loop: {len(configs)} configuration(s) x {args.pairs} run(s) of {args.seconds:g} s between "
              f"floors of {floor_s:g} s: about {total_min:.0f} min", file=sys.stderr)
        result = run_all(args.seconds, progress=lambda line: print(line, file=sys.stderr), pairs=args.pairs,
                         floor_seconds=args.floor_seconds, configs=configs, emulators=emulators)
        for run in result["runs"]:
            print(format_row(run))
        for key, s in result["summary"].items():
            m = s["median"]
            over = m["jitter_over_floor_us"]["p99"]
            v = result["verdict"].get(key)
            print(f"{key}: median of {s['runs']}: jitter p99 {m['jitter_us']['p99']:.0f} us, "
                  f"{'-' if over is None else f'{over:+.0f}'} us over its adjacent floors; overruns "
                  f"{100 * (m['overrun_rate'] or 0):.2f} % of ticks (floor missed "
                  f"{100 * (m['floor_missed_deadline_rate'] or 0):.2f} %); controller cpu p99 "
                  f"{m['control_cpu_us']['p99']:.0f} max {m['control_cpu_us']['max']:.0f} us; fallbacks "
                  f"{s['estimator_fallbacks'] or 'none'}"
                  + ("" if v is None else f"; verdict {'pass' if all(v[k] for k in v if k != 'provisional') else 'FAIL'}"
                     + (f" (provisional: fewer than {MIN_PAIRS} runs)" if v["provisional"] else "")))
        print()
        print(markdown_table(result), end="")
    elif args.what == "view":
        from lab.bench.view import format_row, run as run_view_bench

        check_output_path(args.json)
        _require_range("--seconds", args.seconds, 5.0, 3600.0)
        _require_range("--pairs", args.pairs, 1, 20)
        try:
            import foxglove  # noqa: F401
            import websockets  # noqa: F401
        except ImportError:
            raise UserError("bench view: needs the view extra (foxglove-sdk, websockets): pip install -e '.[view]'") from None
        print(f"bench view: {args.pairs} pair(s) of {args.seconds:g} s runs, without and with a view attached: "
              f"about {args.pairs * 2 * (args.seconds + 10.0) / 60.0:.0f} min", file=sys.stderr)
        result = run_view_bench(args.seconds, args.pairs, progress=lambda line: print(f"bench view: {line}", file=sys.stderr))
        for run in result["runs"]:
            print(format_row(run))
        v = result["verdict"]
        rate = lambda x: "-" if x is None else f"{100 * x:.2f} %"  # noqa: E731
        print(f"view: least delivered {rate(v['delivered_fraction_min'])} of ticks (target >= 95 %); overruns "
              f"{rate(v['overrun_rate_with'])} of ticks with the view, {rate(v['overrun_rate_without'])} without "
              f"(allowance +0.10 %); verdict {'pass' if v['ok'] else 'FAIL'}")
    elif args.what == "controller":
        from estimator.model_store import ModelFormatError
        from estimator.registry import EstimatorSpecError, make_estimator
        from gait.robot import load_robot
        from lab.bench.controller import bench_controller, format_summary

        check_output_path(args.json)
        _require_range("--seconds", args.seconds, 2.0, 600.0)
        _require_range("--repeat", args.repeat, 1, 20)
        try:
            make_estimator(args.estimator, load_robot())
        except (EstimatorSpecError, ModelFormatError, OSError) as exc:
            raise UserError(f"--estimator: {exc}") from None
        result = bench_controller(args.seconds, estimator=args.estimator, terrain=args.terrain, replays=args.repeat,
                                  pace=args.paced, progress=lambda line: print(line, file=sys.stderr))
        print(format_summary(result))
    elif args.what == "bus":
        from lab.bench.bus import bench_bus, format_summary

        check_output_path(args.json)
        result = bench_bus()
        print(format_summary(result))
    elif args.what == "soak":
        from hal.emulator.faults import FaultSpecError, parse_faults
        from lab.bench.soak import SoakError, format_summary, run_soak

        check_output_path(args.json)
        _require_range("--minutes", args.minutes, 0.1, 1440.0, value_format="g")
        try:
            parse_faults(args.faults)
        except FaultSpecError as exc:
            raise UserError(f"--faults: {exc}") from None
        try:
            result = run_soak(args.minutes, args.faults, progress=Progress("soak"))
        except SoakError as exc:
            raise UserError(str(exc)) from None
        print(format_summary(result))
    elif args.what == "engines":
        from pathlib import Path

        from lab.bench.engines import DRAWS, SCHEMA, SEED, EngineError, markdown_table, run as run_engines

        if args.from_json:
            try:
                earlier = json.loads(Path(args.from_json).read_text())
                if not isinstance(earlier, dict) or earlier.get("schema") != SCHEMA:
                    raise ValueError(f"its schema is not {SCHEMA}")
                table = markdown_table(earlier)
            except OSError as exc:
                raise UserError(f"--from-json {args.from_json}: {exc.strerror or exc}") from None
            except (ValueError, KeyError, TypeError, AttributeError, IndexError) as exc:
                raise UserError(f"--from-json {args.from_json}: not a bench engines result: {exc}") from None
            print(table, end="")
            return 0
        check_output_path(args.json)
        check_output_path(args.markdown)
        seed, draws = SEED if args.seed is None else args.seed, DRAWS if args.draws is None else args.draws
        _require_range("--pairs", args.pairs, 0, 20)
        _require_range("--draws", draws, 1, 5)
        try:
            result = run_engines([sys.executable, *(args.python or [])], Path(args.dir) if args.dir else None, seed=seed, draws=draws, pairs=args.pairs,
                                  progress=lambda line: print(f"bench engines: {line}", file=sys.stderr))
        except EngineError as exc:
            raise UserError(str(exc)) from None
        table = markdown_table(result)
        if args.markdown:
            write_text_atomic(args.markdown, table)
        print(table, end="")
    else:  # argparse restricts the choices
        raise UserError(f"unknown benchmark {args.what!r}")
    if args.json:
        write_json_atomic(args.json, result)
    return 0


# Modules that add their own subcommands: each has `register(subparsers)`, and its handlers
# raise UserError for bad input. Imported lazily so `scarab walk` does not load sklearn.
SUBCOMMAND_MODULES = ("lab.cli.emulate", "lab.cli.collect", "lab.cli.estimators", "lab.cli.experiment",
                      "lab.cli.log", "lab.cli.gap", "lab.cli.export", "lab.cli.calibrate",
                      "lab.cli.realities")


def build_parser() -> argparse.ArgumentParser:
    import importlib

    from gait.patterns import GAIT_NAMES

    p = DefaultsArgumentParser(prog="scarab", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).register(sub)

    w = sub.add_parser("walk", help="walk the simulated robot and score the run")
    w.add_argument("--terrain", choices=["flat", "steps", "rough"], default="flat")
    w.add_argument("--gait", choices=list(GAIT_NAMES), default="tripod")
    w.add_argument("--mode", choices=["adaptive", "regular"], default="adaptive")
    w.add_argument("--swing", choices=["triangle", "rectangle", "half-ellipse"], default="triangle")
    w.add_argument("--distance", type=float, default=1.0, help="m along +x")
    w.add_argument("--speed", type=float, default=None, help="m/s (default: the gait's fastest)")
    w.add_argument("--seed", type=int, default=0, help="terrain seed")
    w.add_argument("--estimator", default="recommended", help="KIND or KIND:MODEL_FILE (default: recommended)")
    w.add_argument("--effect", action="append", default=[], help="leg modification, e.g. payload:tibia:+0.031")
    w.add_argument("--json", metavar="PATH", help="write the scarab-walk/1 result")
    w.set_defaults(func=_cmd_walk)

    b = sub.add_parser("bench", help="benchmarks that write JSON")
    b.add_argument("what", choices=["world", "loop", "bus", "soak", "controller", "view", "engines"])
    b.add_argument("--seconds", type=float, default=20.0,
                   help="world: simulated seconds per run; loop, view: seconds of walking per run (60 for the loop's "
                        "verdict); controller: seconds of walking recorded and replayed")
    b.add_argument("--repeat", type=int, default=3,
                   help="controller: replays of the recording; each tick's least CPU time over them is judged (default 3)")
    b.add_argument("--pairs", type=int, default=None,
                   help="loop: daemon runs per configuration, each between two host-floor windows (default 3, "
                        "the fewest the verdict counts); view: pairs of runs without and with a view attached "
                        "(default 3); engines: pairs of effects in the withheld suite (default 2)")
    b.add_argument("--config", action="append", choices=["fifo_off_idle", "fifo_off_load", "fifo_on_idle", "fifo_on_load"],
                   help="loop: run only this configuration (repeatable; default all four)")
    b.add_argument("--emulator", action="append", choices=["own", "in"],
                   help="loop: the world in its own process (own, the default) or in-process (in); both: alternated")
    b.add_argument("--estimator", default="recommended", help="controller: KIND or KIND:MODEL_FILE (default: recommended)")
    b.add_argument("--terrain", choices=["flat", "steps", "rough"], default="rough",
                   help="controller: the terrain of the recorded walk (default rough)")
    b.add_argument("--paced", action="store_true",
                   help="controller: replay on 10 ms deadlines, as the daemon ticks (default: back to back)")
    b.add_argument("--from-json", metavar="PATH",
                   help="loop, engines: print the markdown table of an earlier run's JSON (the README's, "
                        "docs/design/gap-leg-plant.md's), without running")
    b.add_argument("--floor-seconds", type=float, default=None,
                   help="loop: seconds of each window of a bare deadline sleeper (the host's own jitter), "
                        "before and after every run (default: a third of a run, at most 20 s)")
    b.add_argument("--minutes", type=float, default=10.0, help="soak: minutes of walking (default 10)")
    b.add_argument("--faults", default="drop=0.01,corrupt=0.01",
                   help="soak: bus faults of scarab emulate (default drop=0.01,corrupt=0.01)")
    b.add_argument("--python", action="append", metavar="PATH",
                   help="engines: the interpreter of another engine's venv (scripts/engine_venv.sh; repeatable); "
                        "this interpreter's engine runs first")
    b.add_argument("--seed", type=int, help="engines: the withheld suite's seed (default: the slow test's, 20261212)")
    b.add_argument("--draws", type=int, help="engines: draws of every effect in the withheld suite (default 1)")
    b.add_argument("--dir", metavar="DIR", help="engines: where each engine's logs go (default: a new temporary folder)")
    b.add_argument("--markdown", metavar="PATH", help="engines: write the comparison table there too")
    b.add_argument("--json", metavar="PATH")
    b.set_defaults(func=_cmd_bench)
    return p


# The lab extra (pip install '.[sim]'): a robot install has none of these.
LAB_EXTRA = ("mujoco", "matplotlib", "sklearn", "scipy")


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        return args.func(args)
    except UserError as exc:
        print(f"scarab {args.command}: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] not in LAB_EXTRA:
            raise
        print(f"scarab: needs the lab extra, which this install lacks (no module {exc.name!r}): "
              "pip install 'scarabd[sim]', or '.[sim]' from a checkout", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
