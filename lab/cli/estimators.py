"""`scarab collect | train | detect | experiment`: datasets, estimators and the seed's experiments.

  scarab collect --leg LF --targets 1000 --step 0.4mm [--density 3/cm | --random-density]
                 [--effect payload:tibia:+0.031 ...] [--seed N] -o FILE [--json PATH]
  scarab collect --dataset NAME -o FILE          a dataset of the seed's catalogue (--list)
  scarab train LOG... --kind KIND [--history N] [--leg LF] -o MODEL [--json PATH]
  scarab detect LOG --estimator SPEC [--leg LF] [--sum-threshold RAD] [--restart-every N] --json PATH
  scarab experiment NAME|all --json PATH --plots DIR [--report FILE] [--profile full|quick|tiny]

Handlers raise UserError for bad input (one line, exit 2); outputs are written only once
everything has been computed, each through a temporary file and a rename.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from scarabd.cliutil import Progress, UserError, write_json_atomic

DETECT_SCHEMA = "scarab-detect/1"
TRAIN_SCHEMA = "scarab-train/1"
COLLECT_SCHEMA = "scarab-collect/1"
TRAINABLE = ("dynamic", "linear", "poly", "relu", "oe")
DEFAULT_AIR_SWINGS = 60  # ~80 s of motion: enough descents for the decision's 99 % quantile
MAX_AIR_SWINGS = 2000


def register(sub) -> None:
    c = sub.add_parser("collect", help="generate a dataset in the world on the block (scarab-log v1)")
    c.add_argument("--dataset", metavar="NAME", help="a dataset of the seed's catalogue (see --list)")
    c.add_argument("--list", action="store_true", help="list the catalogue's dataset names and exit")
    c.add_argument("--leg", default="LF")
    c.add_argument("--targets", type=int, default=1000, help="random foot targets (default 1000)")
    c.add_argument("--step", metavar="LEN", help="Cartesian interpolation step, e.g. 0.4mm (the default)")
    c.add_argument("--density", metavar="N/cm", help="interpolation density, e.g. 3/cm")
    c.add_argument("--random-density", action="store_true", help="a random 1-10 points per cm per segment")
    c.add_argument("--rest-probability", type=float, default=None,
                   help="chance of resting 10-50 ticks at a target (default 0.25)")
    c.add_argument("--effect", action="append", default=[], help="leg modification, e.g. payload:tibia:+0.031")
    c.add_argument("--seed", type=int, default=0, help="target seed")
    c.add_argument("-o", "--output", metavar="FILE")
    c.add_argument("--json", metavar="PATH", help="write a scarab-collect/1 summary")
    c.set_defaults(func=cmd_collect)

    t = sub.add_parser("train", help="train an estimator model on contact-free logs")
    t.add_argument("logs", nargs="+", metavar="LOG")
    t.add_argument("--kind", required=True, help="linear (ols) | poly | relu | dynamic | oe | recommended")
    t.add_argument("--history", type=int, default=None, help="regressor history size n (default 5)")
    t.add_argument("--hidden", type=int, default=None, help="ReLU hidden layer size (default 100)")
    t.add_argument("--leg", help="the leg to train on, for logs of several legs")
    t.add_argument("--seed", type=int, default=0, help="ReLU initialisation seed; oe: the air swings' seed")
    t.add_argument("--air-swings", type=int, default=None, metavar="N",
                   help=f"oe: calibrate the decision on N of the gait's swings in the air, simulated on the "
                        f"block for the log's leg (default {DEFAULT_AIR_SWINGS}; 0: on held-out windows of the log)")
    t.add_argument("-o", "--output", required=True, metavar="MODEL")
    t.add_argument("--json", metavar="PATH", help="write a scarab-train/1 summary")
    t.set_defaults(func=cmd_train)

    d = sub.add_parser("detect", help="run an estimator over a log: expected positions, errors, contacts")
    d.add_argument("log", metavar="LOG")
    d.add_argument("--estimator", required=True, metavar="SPEC", help="KIND or KIND:MODEL_FILE")
    d.add_argument("--leg", help="the leg of a log without a leg column (default LF), or one leg of several")
    d.add_argument("--sum-threshold", type=float, metavar="RAD",
                   help="decide by sum of |error| over the joints > RAD (the seed's rule) instead of the estimator's")
    d.add_argument("--restart-every", type=int, metavar="TICKS", help="restart the estimator every TICKS rows (a swing)")
    d.add_argument("--json", metavar="PATH", help="write the scarab-detect/1 result")
    d.set_defaults(func=cmd_detect)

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


# --- shared helpers ---------------------------------------------------------------------------------


def _read_log(path: str):
    from lab.logio import LogFormatError, read_log

    try:
        return read_log(path)
    except LogFormatError as exc:
        raise UserError(str(exc)) from None


def _check_output(path: str | None, what: str) -> None:
    if path is None:
        return
    parent = Path(path).parent
    if not parent.is_dir():
        raise UserError(f"{what} {path}: directory {parent} does not exist")


def _robot():
    from gait.robot import load_robot

    return load_robot()


# --- collect -------------------------------------------------------------------------------------------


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
    if not 1 <= args.targets <= 1_000_000:
        raise UserError(f"--targets must be 1 to 1000000, got {args.targets}")
    extra = {} if args.rest_probability is None else {"rest_probability": args.rest_probability}
    try:
        return DatasetSpec("custom", leg=args.leg, targets=args.targets, interp=interp,
                           effects=tuple(args.effect), seed=args.seed, **extra)
    except ValueError as exc:
        raise UserError(str(exc).replace("dataset custom: ", "")) from None


def cmd_collect(args) -> int:
    from lab.datasets import catalogue, collect, write_dataset

    if args.list:
        for name, spec in catalogue().items():
            print(f"{name:14s} {spec.description}")
        return 0
    if not args.output:
        raise UserError("-o FILE is required")
    spec = _collect_spec(args)
    _check_output(args.output, "-o")
    _check_output(args.json, "--json")
    robot = _robot()
    progress = Progress(f"collect {spec.name}")
    wall0 = time.perf_counter()
    log = collect(spec, robot, progress=progress)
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


# --- train ----------------------------------------------------------------------------------------------


def _concat(logs, leg: str | None):
    """One log of one leg from several: each is shifted after the previous with a gap, so no
    history window spans two recordings."""
    from lab.logio import JointLog

    picked = []
    for path, log in logs:
        legs = log.legs()
        if leg is not None:
            if legs and leg not in legs:
                raise UserError(f"{path}: has no rows of leg {leg} (legs: {', '.join(legs)})")
            log = log.select_leg(leg)
        elif len(legs) > 1:
            raise UserError(f"{path}: holds legs {', '.join(legs)}; say which one with --leg")
        picked.append((path, log))
    joints = picked[0][1].joints
    found = {lg for _, log in picked for lg in log.legs()}
    if len(found) > 1:
        raise UserError(f"the logs hold different legs ({', '.join(sorted(found))}); say which one with --leg")
    for path, log in picked:
        if log.joints != joints:
            raise UserError(f"{path}: joints {','.join(log.joints)} differ from {','.join(joints)}")
    if len(picked) == 1:
        return picked[0][1]
    ts, offset = [], 0.0
    for _, log in picked:
        t = log.t - (log.t[0] if len(log) else 0.0) + offset
        ts.append(t)
        offset = (t[-1] if len(t) else offset) + 1.0
    cat = lambda name: None if any(getattr(l, name) is None for _, l in picked) else np.concatenate([getattr(l, name) for _, l in picked])  # noqa: E731
    first = picked[0][1]
    meta = dict(first.meta, source=f"{len(picked)} logs")
    return JointLog(meta, np.concatenate(ts), cat("leg"), joints, np.concatenate([l.set for _, l in picked]),
                    np.concatenate([l.meas for _, l in picked]), cat("contact"))


def _fit(kind: str, log, history: int, hidden: int, seed: int, air_swings: int = DEFAULT_AIR_SWINGS):
    """(save, summary) for a one-leg log: `save(path)` writes the model; the summary is what
    `--json` reports (decision margins or statistics, the training record)."""
    from lab.training.dynamic_fit import fit_dynamic
    from lab.training.regressor_fit import train_regressor
    from gait.robot import JOINT_NAMES

    if kind in ("dynamic", "oe") and log.joints != JOINT_NAMES:
        raise UserError(f"the {kind} model needs joints {','.join(JOINT_NAMES)}; the logs have {','.join(log.joints)}")
    if kind == "dynamic":
        model = fit_dynamic(log, _robot())
    elif kind == "oe":
        from lab.training.freerun_fit import train_free_run

        leg = (log.legs() or ("LF",))[0]
        model = _train_oe(log, leg, air_swings, seed)
        data = log.sha256()
        cal = model.calibration
        return (lambda path: model.save(path, data_sha256=data)), {
            "leg": leg, "history": None, "data_sha256": data, "training": model.meta,
            "decision": {"drift": cal.drift.tolist(), "cusum_h": cal.cusum_h.tolist(), "r_max": cal.r_max.tolist()}}
    else:
        model = train_regressor(log, kind, history, hidden=hidden, random_state=seed)
    return model.save, {
        "leg": model.leg, "history": model.history, "data_sha256": model.data_sha256, "training": model.training,
        "decision": {"margins": [float(m) for m in model.margins]}}


def _train_oe(log, leg: str, air_swings: int, seed: int):
    """The free-run model, its decision calibrated on `air_swings` swings in the air of `leg`
    (simulated on the block, the seed's Fig. 10b protocol), with progress on stderr."""
    from lab.training.air_calibration import collect_air_swings
    from lab.training.freerun_fit import train_free_run

    robot = _robot()
    air = None
    if air_swings:
        bar = Progress(f"air swings ({air_swings}, {leg})")
        air = collect_air_swings(robot, leg, air_swings, seed=seed, progress=bar)
        bar.done()
    bar = Progress("free-run fit")
    model = train_free_run(log, robot, air_swings=air, leg=leg, progress=bar)
    bar.done()
    model.leg = leg
    return model


def cmd_train(args) -> int:
    from estimator.registry import EstimatorSpecError, resolve_kind
    from estimator.regressors import DEFAULT_HIDDEN, DEFAULT_HISTORY
    from gait.robot import LEG_NAMES

    try:
        kind = resolve_kind(args.kind.strip())
    except EstimatorSpecError as exc:
        raise UserError(f"--kind: {exc}") from None
    if kind not in TRAINABLE:
        raise UserError(f"--kind {args.kind}: the {kind} estimator has no model to train")
    if args.leg is not None and args.leg not in LEG_NAMES:
        raise UserError(f"--leg: unknown leg {args.leg!r}; legs are {', '.join(LEG_NAMES)}")
    if kind in ("dynamic", "oe") and (args.history is not None or args.hidden is not None):
        raise UserError(f"--history and --hidden apply to the regressors (linear, poly, relu), not to {kind}")
    if kind != "relu" and args.hidden is not None:
        raise UserError(f"--hidden applies to relu, not to {kind}")
    if kind != "oe" and args.air_swings is not None:
        raise UserError(f"--air-swings applies to oe, not to {kind}")
    air_swings = DEFAULT_AIR_SWINGS if args.air_swings is None else args.air_swings
    if not 0 <= air_swings <= MAX_AIR_SWINGS:
        raise UserError(f"--air-swings must be 0 to {MAX_AIR_SWINGS}, got {air_swings}")
    history = DEFAULT_HISTORY if args.history is None else args.history
    if not 1 <= history <= 50:
        raise UserError(f"--history must be 1 to 50, got {history}")
    hidden = DEFAULT_HIDDEN if args.hidden is None else args.hidden
    if not 1 <= hidden <= 10000:
        raise UserError(f"--hidden must be 1 to 10000, got {hidden}")
    _check_output(args.output, "-o")
    _check_output(args.json, "--json")
    log = _concat([(p, _read_log(p)) for p in args.logs], args.leg)
    if log.contact is not None and log.contact.any():
        print(f"note: {int(log.contact.sum())} rows have ground-truth contact; training uses every row "
              "(ground truth is for evaluation only)")
    t0 = time.perf_counter()
    try:
        save, summary = _fit(kind, log, history, hidden, args.seed, air_swings)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    seconds = time.perf_counter() - t0
    try:
        save(args.output)
    except (OSError, ValueError) as exc:
        raise UserError(f"-o {args.output}: {exc}") from None
    decision = "; ".join(f"{k} {', '.join(f'{v:.4g}' for v in vs)}" for k, vs in summary["decision"].items())
    print(f"trained {kind} on {len(log)} rows of {summary['leg'] or 'the plant'} in {seconds:.1f} s; "
          f"{decision} -> {args.output}")
    if args.json:
        write_json_atomic(args.json, {
            "schema": TRAIN_SCHEMA, "kind": kind, "requested_kind": args.kind, "output": str(args.output),
            "logs": [str(p) for p in args.logs], "rows": len(log), "seconds": seconds, **summary,
        })
    return 0


# --- detect -----------------------------------------------------------------------------------------------


def cmd_detect(args) -> int:
    from lab.experiments.replay import replay, score
    from estimator.registry import EstimatorSpecError, make_estimator
    from gait.robot import LEG_NAMES

    if args.leg is not None and args.leg not in LEG_NAMES:
        raise UserError(f"--leg: unknown leg {args.leg!r}; legs are {', '.join(LEG_NAMES)}")
    if args.sum_threshold is not None and not args.sum_threshold > 0:
        raise UserError(f"--sum-threshold must be > 0 rad, got {args.sum_threshold}")
    if args.restart_every is not None and args.restart_every < 1:
        raise UserError(f"--restart-every must be >= 1 tick, got {args.restart_every}")
    _check_output(args.json, "--json")
    log = _read_log(args.log)
    robot = _robot()
    try:
        estimator = make_estimator(args.estimator, robot)
    except EstimatorSpecError as exc:
        raise UserError(f"--estimator: {exc}") from None
    legs = log.legs()
    if not legs:
        legs = (args.leg or "LF",)
    elif args.leg is not None:
        if args.leg not in legs:
            raise UserError(f"{args.log}: has no rows of leg {args.leg} (legs: {', '.join(legs)})")
        legs = (args.leg,)
    results = []
    for leg in legs:
        part = log.select_leg(leg)
        try:
            r = replay(estimator, part, leg, restart_every=args.restart_every, sum_threshold=args.sum_threshold)
        except ValueError as exc:
            raise UserError(f"{args.log}: {exc}") from None
        truth = part.contact
        sc = score(r.flag, truth) if truth is not None else None
        flagged = np.flatnonzero(r.flag)
        results.append({
            "leg": leg, "rows": len(part), "flagged_rows": int(len(flagged)),
            "first_flag_t": float(part.t[flagged[0]]) if len(flagged) else None,
            "score": sc,
            "t": part.t.tolist(),
            "expected": np.round(r.expected, 6).tolist(),
            "error": np.round(r.error, 6).tolist(),
            "contact": r.flag.astype(int).tolist(),
            "ground_truth": None if truth is None else truth.astype(int).tolist(),
        })
        line = f"{leg}: {len(part)} rows, {len(flagged)} flagged"
        if len(flagged):
            line += f" (first at t={part.t[flagged[0]]:.2f} s)"
        if sc is not None and sc["events"]:
            lat = sc["latency_ticks"]["median"]
            line += (f"; ground truth: {sc['events']} contact events, recall {100 * sc['recall']:.0f} %"
                     f" (within {sc['detected_within']} ticks {100 * sc['recall_within']:.0f} %), median latency "
                     f"{'n/a' if lat is None else f'{lat:g} ticks'}, sustained recall {100 * sc['sustained_recall']:.0f} %")
        if sc is not None:
            line += f", false alarms {sc['false_alarms']}"
        print(line)
    if args.json:
        write_json_atomic(args.json, {
            "schema": DETECT_SCHEMA, "log": str(args.log), "log_sha256": log.sha256(),
            "estimator": args.estimator, "joints": list(log.joints),
            "decision": "estimator" if args.sum_threshold is None else f"sum_abs_error>{args.sum_threshold:g}",
            "restart_every": args.restart_every, "legs": results,
        })
    return 0


# --- experiment ------------------------------------------------------------------------------------------


def cmd_experiment(args) -> int:
    from lab import experiments
    from lab.experiments.context import PROFILES, Context
    from lab.experiments.report import render_report, write_outputs

    names = experiments.names()
    if args.name == "list":
        for n in names:
            print(f"{n:16s} {experiments.describe(n)}")
        print(f"{CONTACT_BENCHMARK:16s} issue 6: every contact estimator on T1-T6, terrains and leg modifications")
        return 0
    if args.name == CONTACT_BENCHMARK:
        return cmd_contact_benchmark(args)
    if args.quick or args.estimators:
        raise UserError(f"--quick and --estimators apply to {CONTACT_BENCHMARK} only")
    if args.name != "all" and args.name not in names:
        raise UserError(f"unknown experiment {args.name!r}; experiments are {', '.join(names)}, all")
    if args.profile not in PROFILES:
        raise UserError(f"--profile must be one of {', '.join(PROFILES)}, got {args.profile!r}")
    if not args.json and not args.plots and not args.report:
        raise UserError("nothing to write: give --json PATH, --plots DIR and/or --report FILE")
    if args.jobs < 1:
        raise UserError(f"--jobs must be >= 1, got {args.jobs}")
    _check_output(args.json, "--json")
    _check_output(args.report, "--report")
    if args.plots:
        plots = Path(args.plots)
        if plots.exists() and not plots.is_dir():
            raise UserError(f"--plots {args.plots}: not a directory")
        if not plots.exists():
            _check_output(args.plots, "--plots")  # created at the end, once everything is computed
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

CONTACT_BENCHMARK = "contact-benchmark"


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
            _check_output(args.plots, "--plots")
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
