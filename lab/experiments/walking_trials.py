"""A walking robot's all-leg log: the emulated robot walks, every leg's goals, readings and
ground-truth contact are recorded tick by tick as `scarab-log v1` (what `scarab collect --walk`
writes, and what `scarab detect` reads).

The controller and the world are those of the lockstep walk (`lab.lockstep_walk`): stand up,
settle, walk along +x with the gait (adaptive by default: each touchdown is decided by the
controller's own estimator), stop and stand. The log holds the walk from the walking command to
the end of the stop: six rows per tick (legs in LEG_NAMES order, one time stamp), row k of a leg
holding the goal sent in tick k, the position read in tick k and whether any part of that leg
touched anything during tick k-1 (as `lab.datasets.record_on_block` writes it: what the reading
of tick k can show). Ground truth is for evaluation; nothing in the controller reads it.

`walk_summary` reads a `scarab-detect/1` result of such a log per leg: the stances (contact
episodes) found within 3 rows, latency, release after lift-off, free rows flagged.
Measurements: docs/detect.md, "A walking robot's log".
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from gait.contact import ContactEstimator
from gait.robot import JOINT_NAMES, LEG_NAMES, Robot
from lab.lockstep_walk import walk_in_world
from lab.logio import JointLog

PERIOD = 0.01
WITHIN = 3  # rows: a stance's touchdown found within this many rows (replay.WITHIN_TICKS)


class WalkFailed(RuntimeError):
    """The robot fell or did not cover the distance in the time allowed; str() says which."""


def walk_log(robot: Robot, estimator: ContactEstimator, *, distance: float, terrain: str = "flat", seed: int = 0,
             gait: str = "tripod", mode: str = "adaptive", speed: float | None = None, effects=(),
             world_robot: Robot | None = None, variant=None,
             progress: Callable[[float], None] | None = None) -> JointLog:
    """Walk `distance` m along +x and return the all-leg log (module docstring). The controller
    is told `robot` and decides touchdowns with `estimator`; the world is built from `world_robot`
    (default: the same), `variant` and `effects` (`lab.lockstep_walk.walk_in_world`). Raises
    WalkFailed if the trunk tilts past 35 deg, touches the ground, or the distance is not covered
    in three times the nominal time + 10 s."""
    run = walk_in_world(robot, estimator, terrain=terrain, seed=seed, distance=distance, gait=gait, mode=mode,
                        effects=effects, speed=speed, record_goals=True, record_readings=True, progress=progress,
                        world_robot=world_robot, variant=variant)
    if run.fall:
        raise WalkFailed(f"the robot fell ({run.fall})")
    if run.walked < distance:
        raise WalkFailed(f"walked only {run.walked:.2f} m of {distance:g} m in {run.walk_ticks * PERIOD:.0f} s")
    # from the walking command on: goals[i] and readings[i] are tick i + 1's; run.contact[i] is
    # what touched during walking tick i, which the reading of the tick after it shows
    s = run.start_tick
    goals, meas = np.array(run.goals[s:]), np.array(run.readings[s:])
    n = len(goals)
    contact = np.vstack([run.contact_at_start[None, :], np.array(run.contact[: n - 1]).reshape(-1, 6)]).astype(bool)
    meta = {"period": repr(PERIOD),
            "source": f"scarab collect --walk: the robot walking in the world ({gait}, {mode}), every leg",
            "walk_m": f"{run.walked:.3f}", "terrain": terrain, "seed": str(seed), "gait": gait, "mode": mode,
            "gait_estimator": str(getattr(estimator, "name", type(estimator).__name__))}
    return JointLog(meta, np.repeat(np.arange(n) * PERIOD, 6), np.tile(np.array(LEG_NAMES, dtype="<U2"), n),
                    JOINT_NAMES, goals.reshape(-1, 3), meas.reshape(-1, 3), contact.reshape(-1))


def walk_summary(detect: dict) -> dict:
    """Per leg of a `scarab-detect/1` result on a walking log (with ground truth): `stances`
    (contact episodes), `found_within` (first flag within WITHIN rows of the touchdown), `missed`,
    `latency` and `release` (rows; median, max), `free_flagged` (share of the rows without
    contact that are flagged, the release lag included). Plus the same over all legs (`all`)."""
    out, pooled = {}, {"stances": 0, "found_within": 0, "missed": 0, "lat": [], "rel": [], "free": 0, "flagged": 0}
    for leg in detect["legs"]:
        eps = leg["episodes"] or []
        lat = [e["latency"] for e in eps if e["latency"] is not None]
        rel = [e["release"] for e in eps if e["release"] is not None]
        fr = leg["free_rows_flagged"]
        row = {"stances": len(eps), "found_within": sum(x <= WITHIN for x in lat), "missed": len(eps) - len(lat),
               "latency": _median_max(lat), "release": _median_max(rel),
               "free_rows": fr["free_rows"], "free_flagged": fr["fraction"]}
        out[leg["leg"]] = row
        for k, v in (("stances", len(eps)), ("found_within", row["found_within"]), ("missed", row["missed"]),
                     ("free", fr["free_rows"]), ("flagged", fr["flagged"])):
            pooled[k] += v
        pooled["lat"] += lat
        pooled["rel"] += rel
    out["all"] = {"stances": pooled["stances"], "found_within": pooled["found_within"], "missed": pooled["missed"],
                  "latency": _median_max(pooled["lat"]), "release": _median_max(pooled["rel"]),
                  "free_rows": pooled["free"],
                  "free_flagged": pooled["flagged"] / pooled["free"] if pooled["free"] else None}
    return out


def late_stances(detect: dict, within: int = WITHIN) -> dict:
    """Per leg of a `scarab-detect/1` result with ground truth: the stances not found within
    `within` rows of their touchdown, as [first row, last row, latency] (latency null: missed)."""
    return {leg["leg"]: [[e["rows"][0], e["rows"][1], e["latency"]] for e in (leg["episodes"] or [])
                         if e["latency"] is None or e["latency"] > within]
            for leg in detect["legs"]}


def _median_max(xs) -> dict:
    return {"median": float(np.median(xs)) if xs else None, "max": int(max(xs)) if xs else None}


def markdown_table(summary: dict) -> str:
    """`walk_summary` as a markdown table, one row per leg and one for all."""
    lines = ["| leg | stances | found within 3 rows | latency median / max | release median / max | free rows flagged |",
             "|---|---|---|---|---|---|"]
    fmt = lambda d: "-" if d["median"] is None else f"{d['median']:g} / {d['max']}"  # noqa: E731
    for leg, r in summary.items():
        ff = "-" if r["free_flagged"] is None else f"{100 * r['free_flagged']:.1f} % of {r['free_rows']}"
        lines.append(f"| {leg} | {r['stances']} | {r['found_within']} | {fmt(r['latency'])} | {fmt(r['release'])} | {ff} |")
    return "\n".join(lines)
