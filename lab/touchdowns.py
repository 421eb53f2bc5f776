"""Scoring swing-phase contact decisions against ground truth (evaluation only).

Tick alignment: the controller at tick k reads positions sampled at the start of tick k, so a
contact that begins during tick j can first be seen at tick j + 1. `observable[k]` is True when
the foot was in contact during tick k - 1; latency is counted from the first observable tick, so
a detection at the first tick that could possibly show the contact has latency 0.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gait.controller import SwingRecord

WITHIN_TICKS = 3


@dataclass(frozen=True)
class SwingOutcome:
    leg: int
    reason: str
    ground_tick: int | None  # first observable contact after the descent began
    latency: int | None  # detection tick - ground tick, for detected touchdowns
    kind: str  # detected | late | premature | missed | no_ground | open_loop


def observable_contacts(contact_during_tick: np.ndarray) -> np.ndarray:
    """(T, 6) contact during tick k -> (T, 6) contact observable at tick k (shift by one)."""
    obs = np.zeros_like(contact_during_tick, dtype=bool)
    obs[1:] = contact_during_tick[:-1]
    return obs


def classify_swing(rec: SwingRecord, observable: np.ndarray, within: int = WITHIN_TICKS) -> SwingOutcome:
    """observable: (T, 6) bool indexed by controller tick."""
    col = observable[:, rec.leg]
    first = rec.descend_tick if rec.descend_tick >= 0 else rec.start_tick
    hits = np.flatnonzero(col[first : rec.end_tick + 1])
    ground = int(first + hits[0]) if len(hits) else None
    if rec.reason == "open_loop":
        return SwingOutcome(rec.leg, rec.reason, ground, None, "open_loop")
    if rec.reason == "final":
        return SwingOutcome(rec.leg, rec.reason, ground, None, "missed" if ground is not None else "no_ground")
    if ground is None or rec.end_tick < ground:
        return SwingOutcome(rec.leg, rec.reason, ground, None, "premature")
    latency = rec.end_tick - ground
    return SwingOutcome(rec.leg, rec.reason, ground, latency, "detected" if latency <= within else "late")


def summarize(outcomes: list[SwingOutcome], within: int = WITHIN_TICKS) -> dict:
    kinds = [o.kind for o in outcomes]
    touchdowns = sum(k in ("detected", "late", "missed") for k in kinds)
    latencies = [o.latency for o in outcomes if o.latency is not None]
    n_checked = sum(k != "open_loop" for k in kinds)
    return {
        "swings": len(outcomes),
        "touchdowns": touchdowns,
        "detected_within": within,
        "detected": kinds.count("detected"),
        "late": kinds.count("late"),
        "missed": kinds.count("missed"),
        "premature": kinds.count("premature"),
        "no_ground": kinds.count("no_ground"),
        "recall": (kinds.count("detected") / touchdowns) if touchdowns else None,
        "premature_per_100_swings": (100.0 * kinds.count("premature") / n_checked) if n_checked else None,
        "latency_ticks": {
            "median": float(np.median(latencies)) if latencies else None,
            "p95": float(np.percentile(latencies, 95)) if latencies else None,
            "max": int(max(latencies)) if latencies else None,
        },
    }
