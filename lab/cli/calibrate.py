"""`scarab calibrate`: the oe model calibrated offline on a log of swings in the air.

  scarab calibrate LOG -o MODEL [--leg LEG] [--max-nfev N] [--json PATH]

LOG: what `scarabctl calibrate` recorded on the robot (its air-swings.csv), or any scarab-log of
free swings in the air, one swing per segment (a time gap between swings). Per leg the model is
fitted with the full free-run fit (`lab.training.freerun_fit.free_run_fit`, scipy) on two swings
in three, and its decision levels are set on the descents of the third, held out, as the daemon
does (`estimator.oe.split_swings`, `descent_residuals`). The descents are the log's own: its
`descending` column where it has one (the daemon writes the gait's flag), else from the apex of
each swing's goals. The model records where its levels came from (`levels_source`):
`robot-air-swings` for a log the daemon recorded, `log-air-swings` for any other.

One leg: -o is the model file. Several (a log of several legs, no --leg): -o is a folder,
created if needed, that gets `oe-LEG.model` for each, as the daemon writes them. Outputs are
written only once every leg is done, each through a temporary file and a rename.
"""
from __future__ import annotations

import csv
import time
from pathlib import Path

import numpy as np

from lab.cli.inputs import check_output, read_log
from scarabd.cliutil import Progress, UserError, write_json_atomic

SCHEMA = "scarab-calibrate/1"
DEFAULT_MAX_NFEV = 60  # as `scarab train --kind oe`


def register(sub) -> None:
    c = sub.add_parser("calibrate", help="calibrate the oe model on a log of swings in the air "
                                         "(scarabctl calibrate's): the full fit, levels on held-out swings")
    c.add_argument("log", metavar="LOG", help="scarab-log v1 of swings in the air, one swing per segment")
    c.add_argument("-o", "--output", required=True, metavar="MODEL",
                   help="the model file; for a log of several legs (no --leg) a folder that gets oe-LEG.model each")
    c.add_argument("--leg", help="calibrate this leg only, for a log of several legs (default: every leg it holds)")
    c.add_argument("--max-nfev", type=int, default=DEFAULT_MAX_NFEV, metavar="N",
                   help="iterations of the free-run fit per leg")
    c.add_argument("--json", metavar="PATH", help="write a scarab-calibrate/1 summary")
    c.set_defaults(func=cmd_calibrate)


def descending_column(path: str, n_rows: int) -> np.ndarray | None:
    """The log's `descending` column (the gait checks for contact on that row), or None."""
    return flag_column(path, n_rows, "descending")


def flag_column(path: str, n_rows: int, name: str) -> np.ndarray | None:
    """A 0/1 column of the log that scarab-log readers ignore (the daemon writes `descending` and
    `stale`), or None if it has none; UserError naming the row of a bad value."""
    with open(path, newline="", encoding="utf-8") as f:
        f.readline()  # the scarab-log header
        lines = (line for line in f if line.strip() and not line.startswith("#"))
        reader = csv.reader(lines)
        try:
            columns = next(reader)
        except StopIteration:
            return None
        if name not in columns:
            return None
        i = columns.index(name)
        out = np.zeros(n_rows, dtype=bool)
        for k, row in enumerate(reader):
            if k >= n_rows or i >= len(row) or row[i].strip() not in ("0", "1"):
                raise UserError(f"{path}: data row {k + 1}: {name} must be 0 or 1")
            out[k] = row[i].strip() == "1"
    return out


def swings_of(log, descending: np.ndarray | None, robot, leg: str, stale: np.ndarray | None = None):
    """One leg's swings (`estimator.oe.RecordedSwing`), one per segment with a descent; a swing
    with a `stale` row (a reading that was not fresh) is left out, as the daemon leaves it out."""
    from estimator.oe import RecordedSwing
    from lab.training.air_calibration import swing_descents

    if descending is not None:
        bounds = []
        for a, b in log.segment_bounds():
            d = np.flatnonzero(descending[a:b])
            if len(d):
                bounds.append((a, a + int(d[0]), b))
    else:
        bounds = swing_descents(log, robot, leg)
    if stale is not None:
        bounds = [(a, d, b) for a, d, b in bounds if not stale[a:b].any()]
    return [RecordedSwing(log.set[a:b], log.meas[a:b], d - a) for a, d, b in bounds], bounds


def calibrate_leg(log, descending, robot, leg: str, max_nfev: int, progress=None, stale=None) -> tuple:
    """(model, summary) of one leg: the scipy fit on the fit swings, levels on the held-out ones."""
    from estimator.freerun import GravityShape
    from estimator.oe import FreeRunModel, descent_residuals, split_swings
    from estimator.oe_decision import FootLever, calibrate
    from lab.training.freerun_fit import WINDOW, free_run_fit, sensitivity_rms

    swings, bounds = swings_of(log, descending, robot, leg, stale)
    fit_idx, held_idx = split_swings(len(swings))
    if not fit_idx or not held_idx:
        raise UserError(f"leg {leg}: {len(swings)} swing(s) with a descent in the log; need at least 3 "
                        "(two in three are fitted, the third sets the levels)")
    rows = np.concatenate([np.arange(bounds[i][0], bounds[i][2]) for i in fit_idx])
    fit_log = log.take(rows)  # the held-out swings cut out: a time gap between the swings left
    shortest = min(bounds[i][2] - bounds[i][0] for i in fit_idx)
    length = min(WINDOW, shortest - 3)  # every fit swing gives at least one free-run window
    if length < 20:
        raise UserError(f"leg {leg}: the swings are too short to fit on ({shortest} rows; need 23 or more)")
    grav = GravityShape.from_robot(robot)
    fit = free_run_fit(fit_log, grav, length=length, max_nfev=max_nfev, progress=progress)
    model = FreeRunModel(fit.params, grav, None, psi_rms=sensitivity_rms(fit.params, fit_log, grav), leg=leg)
    lever = FootLever.from_robot(robot)
    res, dirs = descent_residuals(model, [swings[i] for i in held_idx], lever)
    model.calibration = calibrate(res, dirs, by_tick=True)
    rms = np.sqrt(np.mean(np.concatenate(res) ** 2, axis=0))
    model.meta = {"calibration": "air-swing descents of the log, held out", "fit": "lab.training.freerun_fit (scipy)",
                  "fit_seconds": round(fit.seconds, 3), "windows": fit.windows, "window_ticks": length,
                  "free_run_rmse_fit": fit.free_run_rmse.tolist(), "fit_swings": len(fit_idx),
                  "held_out_swings": len(held_idx), "held_out_rms": rms.tolist(),
                  "descents": "descending column" if descending is not None else "apex of the goals"}
    cal = model.calibration
    return model, {"swings": len(swings), "fit_swings": len(fit_idx), "held_out_swings": len(held_idx),
                   "held_out_descent_samples": int(sum(len(r) for r in res)), "held_out_rms": rms.tolist(),
                   "free_run_rmse_fit": fit.free_run_rmse.tolist(), "fit_seconds": fit.seconds,
                   "levels": {"drift": cal.drift.tolist(), "cusum_h": cal.cusum_h.tolist(), "r_max": cal.r_max.tolist()}}


def cmd_calibrate(args) -> int:
    from gait.robot import JOINT_NAMES, LEG_NAMES, load_robot
    from scarabd.calibration import model_name

    if args.leg is not None and args.leg not in LEG_NAMES:
        raise UserError(f"--leg: unknown leg {args.leg!r}; legs are {', '.join(LEG_NAMES)}")
    if not 1 <= args.max_nfev <= 10_000:
        raise UserError(f"--max-nfev must be 1 to 10000, got {args.max_nfev}")
    check_output(args.json, "--json")
    log = read_log(args.log)
    if log.joints != JOINT_NAMES:
        raise UserError(f"{args.log}: the oe model needs joints {','.join(JOINT_NAMES)}; the log has {','.join(log.joints)}")
    legs = log.legs()
    if args.leg is not None:
        if legs and args.leg not in legs:
            raise UserError(f"{args.log}: has no rows of leg {args.leg} (legs: {', '.join(legs)})")
        legs = (args.leg,)
    elif not legs:
        legs = ("LF",)  # a one-leg log without a leg column
    many = len(legs) > 1
    out = Path(args.output)
    if many:
        if out.exists() and not out.is_dir():
            raise UserError(f"-o {out}: the log holds legs {', '.join(legs)}, so -o names a folder (oe-LEG.model "
                            "each), and this is a file; or pick one leg with --leg")
    else:
        check_output(str(out), "-o")
    descending = descending_column(args.log, len(log))
    stale = flag_column(args.log, len(log), "stale")
    robot = load_robot()
    source = "robot-air-swings" if log.meta.get("recorded_by") == "scarabd" else "log-air-swings"
    data = log.sha256()
    t0 = time.perf_counter()
    results = {}
    for leg in legs:
        pick = (log.leg == leg) if log.leg is not None else np.ones(len(log), dtype=bool)
        part = log.take(np.flatnonzero(pick))
        bar = Progress(f"free-run fit {leg}")
        model, summary = calibrate_leg(part, None if descending is None else descending[pick], robot, leg,
                                       args.max_nfev, bar, None if stale is None else stale[pick])
        bar.done()
        model.provenance = {"levels_source": source, "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                            "swings": summary["swings"], "legs": list(legs), "leg": leg, "log": Path(args.log).name,
                            "log_sha256": data, "log_source": log.meta.get("source"), "held_out_every": 3}
        results[leg] = (model, summary)
    paths = {}
    if many:
        out.mkdir(parents=True, exist_ok=True)
    for leg, (model, summary) in results.items():
        path = out / model_name(leg) if many else out
        try:
            model.save(path, data_sha256=data)
        except (OSError, ValueError) as exc:
            raise UserError(f"-o {path}: {exc}") from None
        paths[leg] = str(path)
        lv = summary["levels"]
        print(f"{leg}: {summary['swings']} swings ({summary['fit_swings']} fitted, {summary['held_out_swings']} held out); "
              f"held-out descent RMS femur {1e3 * summary['held_out_rms'][1]:.1f} tibia {1e3 * summary['held_out_rms'][2]:.1f} "
              f"mrad; drift {1e3 * lv['drift'][1]:.1f}/{1e3 * lv['drift'][2]:.1f}, h {1e3 * lv['cusum_h'][1]:.1f}/"
              f"{1e3 * lv['cusum_h'][2]:.1f}, r_max {1e3 * lv['r_max'][1]:.1f}/{1e3 * lv['r_max'][2]:.1f} mrad "
              f"(levels: {source}) -> {path}")
    if args.json:
        write_json_atomic(args.json, {
            "schema": SCHEMA, "log": str(args.log), "log_sha256": data, "levels_source": source,
            "seconds": time.perf_counter() - t0,
            "legs": {leg: {"model": paths[leg], **summary} for leg, (_, summary) in results.items()},
            "spec": "oe:" + ",".join(paths[leg] for leg in LEG_NAMES) if len(paths) == len(LEG_NAMES) else None})
    return 0
