"""`scarab realities list [REALITY ...] [--json]`: the generated test realities and what each
one's world is (lab/realities, docs/design/test-realities.md).

`scarab realities withheld [--realities R ...] [--draws N] [--pairs N] [--jobs N] --json PATH
[--markdown PATH] [--dir DIR]`: the gap tool's withheld-effect suite in each reality.

`scarab realities contact [--realities R ...] [--quick] [--no-ours] --json PATH [--markdown PATH]
[--cache DIR]`: the contact benchmark (oe and the seed's linear regressor) in each reality.

`scarab realities detect [--realities R ...] [--no-ours] --json PATH [--markdown PATH] [--dir DIR]`:
oe trained on free motion only, `scarab detect` on continuous contact trials (lab/cli/realities_detect.py).

REALITY is FAMILY (instance 0), FAMILY#N, or all."""
from __future__ import annotations

import json

from scarabd.cliutil import UserError, check_output_path, write_json_atomic, write_text_atomic


def register(sub) -> None:
    r = sub.add_parser("realities", help="generated test realities: worlds the tools were not built on")
    rs = r.add_subparsers(dest="realities_command", required=True)
    ls = rs.add_parser("list", help="each reality's servo constants and structures")
    ls.add_argument("realities", nargs="*", default=["all"], metavar="REALITY")
    ls.add_argument("--json", action="store_true", help="one JSON object per line")
    ls.set_defaults(func=cmd_list)
    w = rs.add_parser("withheld", help="the gap tool's withheld-effect suite in each reality")
    w.add_argument("--realities", nargs="+", default=["all"], metavar="REALITY")
    w.add_argument("--seed", type=int, default=None, help="the suite's draw (default: the test's)")
    w.add_argument("--draws", type=int, default=1, help="draws of every effect (default 1)")
    w.add_argument("--pairs", type=int, default=2, help="pairs of effects (default 2)")
    w.add_argument("--jobs", type=int, default=1, help="realities diagnosed at once (default 1)")
    w.add_argument("--dir", default="scarab-realities-withheld", help="where the logs go (kept, reused)")
    w.add_argument("--json", required=True, metavar="PATH", help="write the scarab-realities-withheld/1 result")
    w.add_argument("--markdown", metavar="PATH", help="also write the table")
    w.set_defaults(func=cmd_withheld)
    c = rs.add_parser("contact", help="the contact benchmark (oe and the seed's linear regressor) in each reality")
    c.add_argument("--realities", nargs="+", default=["all"], metavar="REALITY")
    c.add_argument("--quick", action="store_true",
                   help="the benchmark's quick plan (small datasets, 0.4 m walks) on every modification")
    c.add_argument("--no-ours", action="store_true", help="leave our own world out")
    c.add_argument("--cache", default="scarab-realities-contact", help="datasets and models, per reality (kept, reused)")
    c.add_argument("--json", required=True, metavar="PATH", help="write the scarab-realities-contact/1 result")
    c.add_argument("--markdown", metavar="PATH", help="also write the table")
    c.set_defaults(func=cmd_contact)
    from lab.cli import realities_detect  # lab/experiments/continuous_trials.py

    realities_detect.register(rs)


def _realities(texts):
    from lab.realities.families import parse_realities

    try:
        return parse_realities(texts)
    except ValueError as exc:
        raise UserError(str(exc)) from None


def check_outputs(args) -> None:
    """--json (and --markdown) must be writable before a suite starts, not after it ran."""
    check_output_path(args.json)
    if args.markdown:
        check_output_path(args.markdown)


def write_outputs(args, out: dict, table: str) -> int:
    """The result to --json, the table to --markdown and to stdout."""
    write_json_atomic(args.json, out)
    if args.markdown:
        write_text_atomic(args.markdown, table)
    print(table, end="")
    return 0


def cmd_list(args) -> int:
    for r in _realities(args.realities):
        print(json.dumps(r.as_dict()) if args.json else r.describe())
    return 0


def cmd_withheld(args) -> int:
    from lab.realities import withheld

    realities = _realities(args.realities)
    for name in ("draws", "pairs", "jobs"):
        if getattr(args, name) < (1 if name == "jobs" else 0):
            raise UserError(f"--{name} must be >= {1 if name == 'jobs' else 0}")
    check_outputs(args)
    out = withheld.run_suite(realities, args.dir, withheld.SEED if args.seed is None else args.seed,
                             args.draws, args.pairs, args.jobs)
    table = withheld.markdown_table(out)
    return write_outputs(args, out, table)


def cmd_contact(args) -> int:
    from lab.realities import contact
    from scarabd.cliutil import Progress

    realities = _realities(args.realities)
    check_outputs(args)
    progress = Progress("realities contact")
    try:
        out = contact.run_contact(realities, args.cache, quick=args.quick, include_ours=not args.no_ours,
                                  progress=progress, on_reality=lambda partial: write_json_atomic(args.json, partial))
    finally:
        progress.done()
    table = contact.markdown_table(out)
    return write_outputs(args, out, table)
