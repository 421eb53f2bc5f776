"""`scarab log`: logs from elsewhere into scarab-log v1.

    scarab log export FILE.mcap --csv OUT        a telemetry recording of scarabctl record
    scarab log import bam RUN.json ... -o OUT    BAM pendulum-bench runs (lab.gap.bam): Rhoban's XL-330,
                                                 the qua-robotics fork's Feetech STS3032
    scarab log import wizard FILE.csv ... -o OUT Dynamixel Wizard position-step exports (lab.gap.wizard_csv)
"""
from __future__ import annotations

import sys

from scarabd.cliutil import Progress, UserError, check_output_path


def _cmd_export(args) -> int:
    from lab.mcap_export import RecordingError, export_log

    check_output_path(args.csv)
    progress = Progress(f"export {args.mcap}")
    try:
        result = export_log(args.mcap, args.csv, progress)
    except RecordingError as exc:
        raise UserError(str(exc)) from None
    finally:
        progress.done()
    for w in result.warnings:  # gaps and truncation are never silent
        print(f"scarab log export: warning: {w}", file=sys.stderr)
    tr = result.tick_rows
    print(f"{args.csv}: {result.rows} rows, {tr.ticks} ticks ({tr.first_tick}..{tr.last_tick}), "
          f"{tr.missing} missing, from {result.recording.chunks} chunks"
          + ("" if result.recording.problem is None else " (file incomplete)"))
    return 0


def _cmd_import(args) -> int:
    if args.format == "wizard":
        if args.model_kp is not None:
            raise UserError("--model-kp: only for bam runs")
        from lab.gap.wizard_csv import WizardFormatError, import_recordings

        try:
            print(import_recordings(args.runs, args.output, args.period, args.goal, args.before, args.after))
        except WizardFormatError as exc:
            raise UserError(str(exc)) from None
        return 0
    for option in ("goal", "before", "after"):
        if getattr(args, option) is not None:
            raise UserError(f"--{option}: only for wizard recordings")
    from lab.gap.bam import BamFormatError, import_runs

    try:
        print(import_runs(args.runs, args.output, args.period, args.model_kp))
    except BamFormatError as exc:
        raise UserError(str(exc)) from None
    return 0


def register(sub) -> None:
    p = sub.add_parser("log", help="logs into scarab-log v1: export a telemetry recording, import other benches")
    lsub = p.add_subparsers(dest="log_command", required=True, metavar="ACTION")
    e = lsub.add_parser("export", help="write a recording's ticks as scarab-log v1 CSV")
    e.add_argument("mcap", metavar="FILE.mcap", help="a recording made by scarabctl record")
    e.add_argument("--csv", required=True, metavar="OUT", help="the scarab-log v1 file to write")
    e.set_defaults(func=_cmd_export)
    i = lsub.add_parser("import", help="convert logs recorded elsewhere to scarab-log v1")
    i.add_argument("format", choices=["bam", "wizard"],
                   help="bam: BAM pendulum runs (JSON, processed or raw; Dynamixel XL-330, Feetech STS3032); wizard: Dynamixel Wizard graph "
                        "exports (CSV) of a Present Position step")
    i.add_argument("runs", nargs="+", metavar="RUN", help="run files, recorded one after another")
    i.add_argument("-o", "--output", required=True, metavar="OUT", help="the scarab-log v1 file to write")
    i.add_argument("--period", type=float, default=None,
                   help="resample onto this step in s (default: the runs' own dt; 0.005 for raw runs and wizard)")
    i.add_argument("--model-kp", type=float, default=None, metavar="KP",
                   help="bam: write KP as every run's P-gain register, so the model is not told a gain change "
                        "(the recorded registers stay in the header as kp_recorded_by_time=)")
    i.add_argument("--goal", type=int, default=None, metavar="TICKS",
                   help="wizard: the step's goal in ticks (default: estimated, the settled value plus the compliance error)")
    i.add_argument("--before", type=float, default=None, metavar="S",
                   help="wizard: keep only S seconds of rest before each run's motion (default: all of it)")
    i.add_argument("--after", type=float, default=None, metavar="S",
                   help="wizard: keep only S seconds after each run's motion start (default: all of it)")
    i.set_defaults(func=_cmd_import)
