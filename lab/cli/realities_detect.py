"""`scarab realities detect [--realities R ...] [--no-ours] [--walk METRES] [--dir DIR] --json PATH [--markdown PATH]`:
per reality, oe trained on free motion only (`--air-swings 0`), then `scarab detect` on
T1-T6-style continuous trials made in that reality, and on a walking robot's all-leg log made in
that reality with oe trained there on the gait's swing (lab/experiments/continuous_trials.py)."""
from __future__ import annotations

from scarabd.cliutil import UserError, write_json_atomic

WALK_M = 2.0  # per terrain: ~110-120 s of walking, ~35-40 stances per leg
MAX_WALK_M = 50.0


def register(rs) -> None:
    d = rs.add_parser("detect", help="oe trained on free motion only, scarab detect on continuous contact trials, "
                                     "in each reality")
    d.add_argument("--realities", nargs="+", default=[], metavar="REALITY",
                   help="generated realities (FAMILY, FAMILY#N, all; default: none, our world only)")
    d.add_argument("--no-ours", action="store_true", help="leave our own world out")
    d.add_argument("--walk", type=float, default=WALK_M, metavar="METRES",
                   help=f"also walk this far on flat and on rough ground in each reality, oe trained there on the "
                        f"gait's swing, scarab detect on every leg (default {WALK_M:g}; 0: no walk)")
    d.add_argument("--dir", default="scarab-realities-detect", help="logs, models and detect results, per reality "
                                                                    "(kept, reused)")
    d.add_argument("--json", required=True, metavar="PATH", help="write the scarab-realities-detect/1 result")
    d.add_argument("--markdown", metavar="PATH", help="also write the table")
    d.set_defaults(func=cmd_detect)


def cmd_detect(args) -> int:
    import sys

    from lab.cli.realities import check_outputs, write_outputs
    from lab.experiments import continuous_trials
    from lab.realities.families import parse_realities

    try:
        realities = parse_realities(args.realities) if args.realities else []
    except ValueError as exc:
        raise UserError(str(exc)) from None
    if args.no_ours and not realities:
        raise UserError("--no-ours leaves nothing to run; name --realities")
    if not 0 <= args.walk <= MAX_WALK_M:
        raise UserError(f"--walk must be 0 to {MAX_WALK_M:g} m, got {args.walk:g}")
    check_outputs(args)
    say = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731
    out = continuous_trials.run(realities, args.dir, include_ours=not args.no_ours, say=say, walk=args.walk,
                                on_reality=lambda partial: write_json_atomic(args.json, partial))
    return write_outputs(args, out, continuous_trials.markdown_table(out))
