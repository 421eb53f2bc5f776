"""Contact benchmark: swing outcomes -> the benchmark's metrics (pure).

A swing's outcome follows `lab.touchdowns` (detected within 3 ticks | late | missed |
premature | no_ground | open_loop; latency counted from the first tick that can show the
contact). A block trial (T1-T6) is one swing checked from its first row, scored the same way
by `trial_outcome`. Late in millimetres: a detection is `late_5mm` when the commanded foot
travelled more than 5 mm from where it was commanded when the contact began (the leg kept
pushing into what it met).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lab.touchdowns import SwingOutcome

WITHIN_TICKS = 3
LATE_PUSH_M = 0.005
# The claim's criteria, for our estimator on the modified legs.
MIN_RECALL = 0.99
MAX_PREMATURE_PER_100 = 1.0
MAX_MEDIAN_LATENCY = 2.0


FIRST_SWINGS = 5  # the swings of each leg after a change that are measured apart


@dataclass(frozen=True)
class Scored:
    outcome: SwingOutcome
    push_m: float | None
    index: int | None = None  # the swing's number for its leg (1 = the first after a change)
    past_nominal: bool = False  # the leg was still descending when the nominal foothold was commanded


def trial_outcome(flag: np.ndarray, truth: np.ndarray, within: int = WITHIN_TICKS) -> SwingOutcome:
    """One block trial as one swing: the first flag is where the leg would have stopped."""
    flags, hits = np.flatnonzero(flag), np.flatnonzero(truth)
    first_flag = int(flags[0]) if len(flags) else None
    ground = int(hits[0]) if len(hits) else None
    if first_flag is None:
        return SwingOutcome(0, "final", ground, None, "missed" if ground is not None else "no_ground")
    if ground is None or first_flag < ground:
        return SwingOutcome(0, "contact", ground, None, "premature")
    latency = first_flag - ground
    return SwingOutcome(0, "contact", ground, latency, "detected" if latency <= within else "late")


def _stats(values, scale: float = 1.0) -> dict:
    if not len(values):
        return {"median": None, "p90": None, "max": None}
    v = np.asarray(values, dtype=float) * scale
    return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "max": float(v.max())}


def summarize(swings: list[Scored]) -> dict:
    """The benchmark's metrics over swings (of one or several walks or trials)."""
    kinds = [s.outcome.kind for s in swings]
    touchdowns = sum(k in ("detected", "late", "missed") for k in kinds)
    checked = sum(k != "open_loop" for k in kinds)
    latencies = [s.outcome.latency for s in swings if s.outcome.latency is not None]
    pushes = [s.push_m for s in swings if s.push_m is not None]
    late_mm = sum(p > LATE_PUSH_M for p in pushes)
    premature = kinds.count("premature")
    holes = [s for s in swings if s.past_nominal]
    return {
        "swings": len(swings),
        "touchdowns": touchdowns,
        "detected": kinds.count("detected"),
        "late": kinds.count("late"),
        "missed": kinds.count("missed"),
        "premature": premature,
        "no_ground": kinds.count("no_ground"),
        "recall": kinds.count("detected") / touchdowns if touchdowns else None,
        "premature_per_100_swings": 100.0 * premature / checked if checked else None,
        "latency_ticks": _stats(latencies),
        "latencies": [int(v) for v in latencies],
        "late_5mm": int(late_mm),
        "late_5mm_per_100_touchdowns": 100.0 * late_mm / touchdowns if touchdowns else None,
        "push_mm": _stats(pushes, 1000.0),
        # descents past the nominal ground (into a hole): swings, and premature stops among them
        "past_nominal": {"swings": len(holes), "premature": sum(s.outcome.kind == "premature" for s in holes)},
    }


def by_swing_after_change(swings: list[Scored], first: int = FIRST_SWINGS) -> dict:
    """summarize() of each leg's first `first` swings after a change and of the later ones."""
    return {"first_swings": first,
            "first": summarize([s for s in swings if s.index is not None and s.index <= first]),
            "later": summarize([s for s in swings if s.index is not None and s.index > first])}


def meets_must_show(m: dict) -> dict:
    """Each criterion of the issue's must-show, and all of them (None where not measurable)."""
    rec, pre, lat = m.get("recall"), m.get("premature_per_100_swings"), m.get("latency_ticks", {}).get("median")
    out = {
        "recall": None if rec is None else rec >= MIN_RECALL,
        "premature": None if pre is None else pre <= MAX_PREMATURE_PER_100,
        "median_latency": None if lat is None else lat <= MAX_MEDIAN_LATENCY,
    }
    out["all"] = all(v is True for v in out.values())
    return out
