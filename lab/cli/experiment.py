"""`scarab experiment NAME|all|list|contact-benchmark`: the seed thesis's chapter 5 experiments,
and the contact benchmark (issue 6).

  scarab experiment NAME|all --json PATH --plots DIR [--report FILE] [--profile full|quick|tiny]
  scarab experiment contact-benchmark --json PATH --plots DIR [--quick] [--estimators KIND ...]

Everything is validated before the (long) run; JSON, PNGs and the report are written only at
the end. Bad input is a UserError (one line, exit 2).
"""
from __future__ import annotations

import os
import time
from pathlib import Path

from lab.cli.inputs import check_output
from scarabd.cliutil import Progress, UserError, write_json_atomic

CONTACT_BENCHMARK = "contact-benchmark"


def register(sub) -> None:
    e = sub.add_parser("experiment", help="the seed thesis's chapter 5 experiments")
    e.add_argument("name", metavar="NAME", help="an experiment name, or all (see 'scarab experiment list')")
    e.add_argument("--json", metavar="PATH", help="write the scarab-experiment/1 result")
    e.add_argument("--plots", metavar="DIR", help="directory for the PNG figures")
    e.add_argument("--report", metavar="FILE", help="markdown report (default: DIR/NAME.md)")
    e.add_argument("--profile", default="full", help="full | quick | tiny (dataset sizes and repeats)")
    e.add_argument("--cache", metavar="DIR", help="dataset cache (default $SCARAB_CACHE or ~/.cache/scarabd/datasets)")
    e.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="worker processes")
    # contact-benchmark only (issue 6; cmd_contact_benchmark below)
    e.add_argument("--quick", action="store_true", help="contact-benchmark: a small subset (< 2 min)")
    e.add_argument("--estimators", nargs="+", metavar="KIND", help="contact-benchmark: estimator kinds (default: all)")
    e.set_defaults(func=cmd_experiment)


def cmd_experiment(args) -> int:
    from lab import experiments
    from lab.experiments.context import PROFILES, Context
    from lab.experiments.report import render_report, write_outputs

    names = experiments.names()
    if args.name == "list":
        for n in names:
            print(f"{n:16s} {experiments.describe(n)}")
        print(f"{CONTACT_BENCHMARK:16s} every contact estimator on T1-T6, terrains and leg modifications")
        return 0
    if args.name == CONTACT_BENCHMARK:
        return cmd_contact_benchmark(args)
    if args.quick or args.estimators:
        raise UserError(f"--quick and --estimators apply to {CONTACT_BENCHMARK} only")
    if args.name != "all" and args.name not in names:
        raise UserError(f"unknown experiment {args.name!r}; experiments are {', '.join(names)}, "
                        f"{CONTACT_BENCHMARK}, all")
    if args.profile not in PROFILES:
        raise UserError(f"--profile must be one of {', '.join(PROFILES)}, got {args.profile!r}")
    if not args.json and not args.plots and not args.report:
        raise UserError("nothing to write: give --json PATH, --plots DIR and/or --report FILE")
    if args.jobs < 1:
        raise UserError(f"--jobs must be >= 1, got {args.jobs}")
    check_output(args.json, "--json")
    check_output(args.report, "--report")
    if args.plots:
        plots = Path(args.plots)
        if plots.exists() and not plots.is_dir():
            raise UserError(f"--plots {args.plots}: not a directory")
        if not plots.exists():
            check_output(args.plots, "--plots")  # created at the end, once everything is computed
    chosen = names if args.name == "all" else [args.name]
    ctx = Context.create(profile=args.profile, cache=args.cache, jobs=args.jobs)
    wall0 = time.perf_counter()
    results = experiments.run(chosen, ctx)
    wall = time.perf_counter() - wall0
    report = args.report or (str(Path(args.plots) / f"{args.name}.md") if args.plots else None)
    document = render_report(results, ctx, wall, figures_dir=args.plots, report_path=report,
                             full=args.name == "all")
    write_outputs(results, ctx, wall, json_path=args.json, plots_dir=args.plots, report_path=report,
                  document=document)
    print(f"{len(results)} experiment(s) in {wall:.0f} s"
          + (f"; report {report}" if report else "") + (f"; JSON {args.json}" if args.json else ""))
    return 0


# --- experiment contact-benchmark (issue 6) -----------------------------------------------------------


def cmd_contact_benchmark(args) -> int:
    """Validates everything before the (long) run; writes JSON, PNGs and report only at the end."""
    from lab.experiments import cb_report
    from lab.experiments.cb_models import KINDS as BENCH_KINDS
    from lab.experiments.contact_benchmark import PLANS, run_benchmark
    from estimator.registry import EstimatorSpecError, resolve_kind
    from scarabd.cliutil import check_output_path

    if not args.json and not args.plots and not args.report:
        raise UserError("nothing to write: give --json PATH, --plots DIR and/or --report FILE")
    if args.profile != "full":
        raise UserError(f"--profile does not apply to {CONTACT_BENCHMARK}; use --quick for the small subset")
    kinds = []
    for text in args.estimators or BENCH_KINDS:
        for name in filter(None, (t.strip() for t in text.split(","))):
            try:
                kind = resolve_kind(name)
            except EstimatorSpecError as exc:
                raise UserError(f"--estimators: {exc}") from None
            if kind not in BENCH_KINDS:
                raise UserError(f"--estimators: {kind} is not benchmarked; choose from {', '.join(BENCH_KINDS)}")
            kinds.append(kind)
    if not kinds:
        raise UserError("--estimators: no estimator named")
    check_output_path(args.json)
    check_output_path(args.report)
    if args.cache and Path(args.cache).exists() and not Path(args.cache).is_dir():
        raise UserError(f"--cache {args.cache}: not a directory")
    if args.plots:
        plots = Path(args.plots)
        if plots.exists() and not plots.is_dir():
            raise UserError(f"--plots {args.plots}: not a directory")
        if not plots.exists():
            check_output(args.plots, "--plots")
    report = args.report or (str(Path(args.plots) / f"{CONTACT_BENCHMARK}.md") if args.plots else None)
    command = "scarab experiment contact-benchmark" + (" --quick" if args.quick else "") + (
        f" --estimators {' '.join(dict.fromkeys(kinds))}" if args.estimators else "") + "".join(
        f" {opt} {val}" for opt, val in (("--json", args.json), ("--plots", args.plots), ("--report", args.report)) if val)
    progress = Progress(CONTACT_BENCHMARK)
    doc = run_benchmark(PLANS["quick" if args.quick else "full"], list(dict.fromkeys(kinds)), cache=args.cache,
                        progress=progress)
    progress.done()
    figs = cb_report.figures(doc)
    document = cb_report.render(doc, args.plots, report, command) if report else None
    if args.json:
        write_json_atomic(args.json, doc)
    cb_report.write_outputs(figs if args.plots else {}, document, args.plots, report)
    ms = doc["must_show"]
    print(f"{CONTACT_BENCHMARK}: {len(doc['results'])} results in {doc['wall_seconds']:.0f} s; must-show "
          + {True: "holds", False: "does not hold", None: "not judged"}[ms["holds"]]
          + (f"; report {report}" if report else "") + (f"; JSON {args.json}" if args.json else ""))
    return 0
