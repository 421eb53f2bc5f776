"""`scarab log export FILE.mcap --csv OUT`: a telemetry recording -> scarab-log v1."""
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


def register(sub) -> None:
    p = sub.add_parser("log", help="telemetry recordings: export MCAP to scarab-log v1")
    lsub = p.add_subparsers(dest="log_command", required=True, metavar="ACTION")
    e = lsub.add_parser("export", help="write a recording's ticks as scarab-log v1 CSV")
    e.add_argument("mcap", metavar="FILE.mcap", help="a recording made by scarabctl record")
    e.add_argument("--csv", required=True, metavar="OUT", help="the scarab-log v1 file to write")
    e.set_defaults(func=_cmd_export)
