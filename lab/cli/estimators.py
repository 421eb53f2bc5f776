"""`scarab train | detect`: train an estimator model on contact-free logs, run one over a log.

  scarab train LOG... --kind KIND [--history N] [--leg LF] [--air-swings N] -o MODEL [--json PATH]
  scarab detect LOG --estimator SPEC [--leg LF] [--sum-threshold RAD] [--restart-every N] [--swings] --json PATH

Handlers raise UserError for bad input (one line, exit 2); outputs are written only once
everything has been computed, each through a temporary file and a rename.

`detect` takes each contiguous segment of the log as one long trajectory of any motion: an
estimator with a continuous mode (oe) decides on every row without swing boundaries and holds a
contact flag until the leg is free again; `--swings` takes each segment as one gait swing
instead (the estimator's gait behaviour: nothing releases). docs/reproduction.md, "Detecting
contacts in a log".

`train --kind oe` sets the decision levels on held-out windows of the log itself (the model's
provenance says `log-holdout`); our simulated world enters only when asked, with --air-swings N
(swings in the air simulated on its block: `simulated-air-swings`). Levels from the robot's own
swings in the air come from `scarabctl calibrate` or `scarab calibrate` (docs/design/calibration.md).
"""
from __future__ import annotations

import sys
import time

import numpy as np

from lab.cli.inputs import check_output, read_log
from scarabd.cliutil import Progress, UserError, write_json_atomic

DETECT_SCHEMA = "scarab-detect/1"
TRAIN_SCHEMA = "scarab-train/1"
TRAINABLE = ("dynamic", "linear", "poly", "relu", "oe")
# Never our world unless asked: the levels come from held-out windows of the log. (60 simulated
# swings, ~80 s of motion, gave the shipped model's levels: estimator/models/README.md.)
DEFAULT_AIR_SWINGS = 0
MAX_AIR_SWINGS = 2000


def register(sub) -> None:
    t = sub.add_parser("train", help="train an estimator model on contact-free logs")
    t.add_argument("logs", nargs="+", metavar="LOG")
    t.add_argument("--kind", required=True, help="linear (ols) | poly | relu | dynamic | oe | recommended")
    t.add_argument("--history", type=int, default=None, help="regressor history size n (default 5)")
    t.add_argument("--hidden", type=int, default=None, help="ReLU hidden layer size (default 100)")
    t.add_argument("--leg", help="the leg to train on, for logs of several legs")
    t.add_argument("--seed", type=int, default=0, help="ReLU initialisation seed; oe: the simulated air swings' seed")
    t.add_argument("--air-swings", type=int, default=None, metavar="N",
                   help="oe: also fit on, and set the decision levels on, N of the gait's swings in the air "
                        "SIMULATED in our world, on its block, for the log's leg (default 0: never our world; the "
                        "levels come from held-out windows of the log. The robot's own swings: scarabctl calibrate)")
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
    d.add_argument("--swings", action="store_true",
                   help="take each log segment as one gait swing (a detection is final, as in the gait) instead of "
                        "one continuous trajectory (the default: a contact flag releases once the leg is free again)")
    d.add_argument("--json", metavar="PATH", help="write the scarab-detect/1 result")
    d.set_defaults(func=cmd_detect)


def _robot():
    from gait.robot import load_robot

    return load_robot()


# --- train ---------------------------------------------------------------------------------------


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
        leg = (log.legs() or ("LF",))[0]
        model = _train_oe(log, leg, air_swings, seed)
        data = log.sha256()
        cal = model.calibration
        return (lambda path: model.save(path, data_sha256=data)), {
            "leg": leg, "history": None, "data_sha256": data, "training": model.meta,
            "levels_source": model.levels_source, "provenance": model.provenance,
            "decision": {"drift": cal.drift.tolist(), "cusum_h": cal.cusum_h.tolist(), "r_max": cal.r_max.tolist()}}
    else:
        model = train_regressor(log, kind, history, hidden=hidden, random_state=seed)
    return model.save, {
        "leg": model.leg, "history": model.history, "data_sha256": model.data_sha256, "training": model.training,
        "decision": {"margins": [float(m) for m in model.margins]}}


def _train_oe(log, leg: str, air_swings: int, seed: int):
    """The free-run model, its decision calibrated on held-out windows of the log, or, with
    `air_swings`, on that many swings in the air of `leg` simulated on our world's block (the
    seed's Fig. 10b protocol); progress on stderr. The model's provenance says which."""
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
    model.provenance = {"levels_source": "simulated-air-swings" if air_swings else "log-holdout",
                        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "leg": leg,
                        "air_swings": air_swings, **({"air_swings_seed": seed} if air_swings else {})}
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
    check_output(args.output, "-o")
    check_output(args.json, "--json")
    log = _concat([(p, read_log(p)) for p in args.logs], args.leg)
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
    levels = f" (levels: {summary['levels_source']})" if summary.get("levels_source") else ""
    print(f"trained {kind} on {len(log)} rows of {summary['leg'] or 'the plant'} in {seconds:.1f} s; "
          f"{decision}{levels} -> {args.output}")
    if args.json:
        write_json_atomic(args.json, {
            "schema": TRAIN_SCHEMA, "kind": kind, "requested_kind": args.kind, "output": str(args.output),
            "logs": [str(p) for p in args.logs], "rows": len(log), "seconds": seconds, **summary,
        })
    return 0


# --- detect --------------------------------------------------------------------------------------


def _finite_rows(a: np.ndarray) -> list:
    """Rows of `a` rounded to 6 decimals for the JSON, a non-finite value as null (a model's free
    run of a joint its decision does not check can diverge on a long trajectory)."""
    rounded = np.round(a, 6).tolist()
    if np.isfinite(a).all():
        return rounded
    return [[v if np.isfinite(v) else None for v in row] for row in rounded]


def cmd_detect(args) -> int:
    from lab.experiments.replay import episodes, free_rows_flagged, replay, runs, score, set_continuous
    from estimator.registry import EstimatorSpecError, make_estimator
    from gait.robot import LEG_NAMES

    if args.leg is not None and args.leg not in LEG_NAMES:
        raise UserError(f"--leg: unknown leg {args.leg!r}; legs are {', '.join(LEG_NAMES)}")
    if args.sum_threshold is not None and not args.sum_threshold > 0:
        raise UserError(f"--sum-threshold must be > 0 rad, got {args.sum_threshold}")
    if args.restart_every is not None and args.restart_every < 1:
        raise UserError(f"--restart-every must be >= 1 tick, got {args.restart_every}")
    check_output(args.json, "--json")
    log = read_log(args.log)
    robot = _robot()
    try:
        estimator = make_estimator(args.estimator, robot)
    except EstimatorSpecError as exc:
        raise UserError(f"--estimator: {exc}") from None
    continuous = not args.swings and set_continuous(estimator)
    mode = "continuous" if continuous else "swings"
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
            with np.errstate(over="ignore", invalid="ignore"):  # a diverging free run: said below, once
                r = replay(estimator, part, leg, restart_every=args.restart_every, sum_threshold=args.sum_threshold)
        except ValueError as exc:
            raise UserError(f"{args.log}: {exc}") from None
        truth = part.contact
        sc = score(r.flag, truth) if truth is not None else None
        flagged = np.flatnonzero(r.flag)
        for j in np.flatnonzero(~np.isfinite(r.expected).all(axis=0)):
            first = int(np.argmax(~np.isfinite(r.expected[:, j])))
            print(f"scarab detect: warning: {leg}: the model's free run of {log.joints[j]} leaves the float range "
                  f"from row {first} on; its expected and error are null there", file=sys.stderr)
        results.append({
            "leg": leg, "rows": len(part), "flagged_rows": int(len(flagged)),
            "first_flag_t": float(part.t[flagged[0]]) if len(flagged) else None,
            "flag_runs": [[int(a), int(b)] for a, b in runs(r.flag)],
            "score": sc,
            "episodes": None if truth is None else episodes(r.flag, truth),
            "free_rows_flagged": None if truth is None else free_rows_flagged(r.flag, truth),
            "t": part.t.tolist(),
            "expected": _finite_rows(r.expected),
            "error": _finite_rows(r.error),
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
            fr = results[-1]["free_rows_flagged"]
            if continuous and fr["free_rows"]:
                rel = [ep["release"] for ep in results[-1]["episodes"] if ep["release"] is not None]
                line += (f", free rows flagged {100 * fr['fraction']:.1f} %"
                         + (f", release after {int(np.median(rel))} rows (median)" if rel else ""))
        print(line)
    if args.json:
        write_json_atomic(args.json, {
            "schema": DETECT_SCHEMA, "log": str(args.log), "log_sha256": log.sha256(),
            "estimator": args.estimator, "joints": list(log.joints),
            "decision": "estimator" if args.sum_threshold is None else f"sum_abs_error>{args.sum_threshold:g}",
            "restart_every": args.restart_every, "mode": mode, "legs": results,
        })
    return 0
