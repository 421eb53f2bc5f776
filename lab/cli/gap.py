"""`scarab gap TARGET [--reference REF] [--plant leg|PLANT.toml] [--json PATH] [--report DIR]`:
the sim-to-real gap diagnosis (issue 7; lab/gap/, docs/gap.md).

`scarab gap ax12a-step [--realdata DIR] [--json PATH] [--doc MD --figure PNG] [--robot-out TOML]`:
our AX-12 against a real AX-12A's step responses, its constants calibrated (lab/gap/ax12a_step.py).

Bad input (unreadable or malformed logs, missing joints, too short, no motion, an unknown plant)
is one line on stderr and exit status 2; outputs are written only when everything is computed."""
from __future__ import annotations

from pathlib import Path

from scarabd.cliutil import Progress, UserError, check_output_path, write_json_atomic


def register(sub) -> None:
    g = sub.add_parser("gap", help="diagnose the sim-to-real gap of a log: where, which effect, how far it shrinks")
    g.add_argument("target", metavar="TARGET",
                   help="scarab-log v1 of the robot (or bench) to diagnose; or ax12a-step: our AX-12 against a "
                        "real AX-12A's step responses (the options below marked ax12a-step)")
    g.add_argument("--reference", metavar="REF", help="a lab log of the same mechanism to calibrate the plant on first")
    g.add_argument("--plant", default="leg", help="leg (a SCARAB leg on its block, default) or a bench PLANT.toml")
    g.add_argument("--leg", help="leg plant: which leg (default: the log's leg, else LF)")
    g.add_argument("--json", metavar="PATH", help="write the scarab-gap/1 result")
    g.add_argument("--report", metavar="DIR", help="write report.md and PNGs into DIR")
    g.add_argument("--realdata", metavar="DIR", help="ax12a-step: the folder of the AX12A_*.csv recordings "
                   "(default: $SCARAB_REALDATA/ax12a-step, else shared/realdata/ax12a-step beside the checkout)")
    g.add_argument("--doc", metavar="MD", help="ax12a-step: write the results section into this markdown file")
    g.add_argument("--figure", metavar="PNG", help="ax12a-step: write the real-against-model plot here")
    g.add_argument("--robot-out", metavar="TOML", help="ax12a-step: write the calibrated robot description here")
    g.set_defaults(func=cmd_gap)


AX12A_STEP = "ax12a-step"
_AX12A_OPTIONS = ("realdata", "doc", "figure", "robot_out")


def cmd_ax12a_step(args) -> int:
    from lab.gap.ax12a_step import run_command

    for name in ("reference", "leg", "report"):
        if getattr(args, name):
            raise UserError(f"--{name} does not apply to {AX12A_STEP}")
    if args.plant != "leg":
        raise UserError(f"--plant does not apply to {AX12A_STEP}")
    progress = Progress(AX12A_STEP)
    try:
        _, lines = run_command(args.realdata, args.json, args.doc, args.figure, args.robot_out, progress)
    finally:
        progress.done()
    print("\n".join(lines))
    return 0


def _read(path: str, what: str):
    from lab.logio import LogFormatError, read_log

    try:
        return read_log(path)
    except LogFormatError as exc:
        raise UserError(f"{what}: {exc}") from None


def _leg_of(log, override: str | None) -> str:
    from gait.robot import LEG_NAMES

    if override:
        if override not in LEG_NAMES:
            raise UserError(f"--leg: unknown leg {override!r}; legs are {', '.join(LEG_NAMES)}")
        return override
    legs = log.legs()
    if len(legs) > 1:
        raise UserError(f"TARGET holds legs {', '.join(legs)}; choose one with --leg")
    return legs[0] if legs else log.meta.get("leg", "LF") if log.meta.get("leg") in LEG_NAMES else "LF"


def make_plant(spec: str, target, leg: str | None):
    if spec == "leg":
        from lab.gap.leg_plant import LegPlant

        return LegPlant(leg=_leg_of(target, leg))
    path = Path(spec)
    if path.suffix.lower() != ".toml":
        raise UserError(f"--plant: expected 'leg' or a PLANT.toml file, got {spec!r}")
    if not path.is_file():
        raise UserError(f"--plant: {spec}: no such file")
    try:
        from lab.gap.bench_plant import load_bench_plant
    except ImportError:
        raise UserError("--plant: bench plants (PLANT.toml) are not available in this build") from None
    try:
        return load_bench_plant(path)
    except (ValueError, OSError, KeyError, TypeError) as exc:
        text = " ".join(str(exc).split())
        raise UserError(f"--plant: {text}" if text.startswith(str(path)) else f"--plant: {spec}: {text}") from None


def cmd_gap(args) -> int:
    from lab.gap.checks import GapInputError
    from lab.gap.diagnose import diagnose

    if args.target == AX12A_STEP:
        return cmd_ax12a_step(args)
    given = [f"--{n.replace('_', '-')}" for n in _AX12A_OPTIONS if getattr(args, n) is not None]
    if given:
        raise UserError(f"{', '.join(given)}: only with TARGET {AX12A_STEP}")

    check_output_path(args.json)
    if args.report:
        rp = Path(args.report)
        if rp.exists() and not rp.is_dir():
            raise UserError(f"--report: {rp} exists and is not a directory")
        parent = rp.parent if str(rp.parent) else Path(".")
        if not parent.is_dir():
            raise UserError(f"--report: directory {parent} does not exist")
    target = _read(args.target, "TARGET")
    reference = _read(args.reference, "--reference") if args.reference else None
    plant = make_plant(args.plant, target, args.leg)
    if hasattr(target, "select_leg") and len(target.legs()) > 1:
        target = target.select_leg(args.leg)
    if reference is not None and len(reference.legs()) > 1:
        leg = getattr(plant, "leg_name", None)
        if leg not in reference.legs():
            raise UserError(f"--reference holds legs {', '.join(reference.legs())}, none is {leg}")
        reference = reference.select_leg(leg)
    progress = Progress("gap")
    try:
        diag = diagnose(plant, target, reference, progress=progress,
                        target_name=args.target, reference_name=args.reference or "REF")
    except GapInputError as exc:
        raise UserError(str(exc)) from None
    except (ValueError, ArithmeticError) as exc:  # the plant rejects the input outside any one candidate
        raise UserError(f"{args.target}: cannot be diagnosed with this plant: {' '.join(str(exc).split())}") from None
    finally:
        progress.done()
    r = diag.result
    v = r["verdict"]
    named = ", ".join(f"{e['effect']}:{e['site']} " + ",".join(f"{k}={x:.4g}" for k, x in e["params"].items())
                      for e in v["effects"]) or v["status"]
    shrink = "n/a" if v["shrink"] is None else f"{100 * v['shrink']:.0f} %"
    print(f"gap before {1000 * r['gap_before']['total']:.2f} mrad (held-out); verdict: {named}; "
          f"gap after {1000 * v['gap_after']['total']:.2f} mrad, shrink {shrink}; {r['elapsed_s']:.1f} s")
    if v["status"] == "unexplained":
        print(f"unexplained: {v['reason']}")
    for w in r["warnings"]:
        print(f"warning: {w}")
    for c in r.get("refused", []):  # a candidate the plant could not replay: named, not a traceback
        print(f"refused {c['effect']}:{c['site']} ({c['stage']}): {c['reason']}")
    if args.report:
        from lab.gap.report import write_report

        write_report(diag, args.report, tuple(plant.joints), plant.period)
    if args.json:
        write_json_atomic(args.json, r)
    return 0
