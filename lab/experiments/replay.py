"""Replaying a log through a contact estimator, and scoring its decisions against ground truth.

`replay` drives a `ContactEstimator` exactly as the gait engine does (gait/contact.py): at row k
it gets the goal in force during the last tick, set[k-1], and the position just read, meas[k];
each contiguous segment of the log is one swing, or, for an estimator in its continuous mode
(`set_continuous`), one long trajectory of any motion. `score` compares the per-row flags with the
log's ground truth (evaluation only; the estimator never sees it): events, recall and latency,
recall_within, sustained_recall, false alarms.

Swing handling and every score's definition: docs/design/contact-benchmark.md ("Replay and scoring").
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lab.logio import JointLog
from gait.contact import ContactEstimator
from gait.robot import JOINT_NAMES, LEG_NAMES

WITHIN_TICKS = 3
GRACE_TICKS = 3
MERGE_GAP = 3


@dataclass(frozen=True)
class Replay:
    expected: np.ndarray  # (N, 3) rad
    error: np.ndarray  # (N, 3) expected - measured, rad
    flag: np.ndarray  # (N,) bool: the decision (the estimator's own, or the summed-error rule)

    @property
    def error_sum(self) -> np.ndarray:
        return np.abs(self.error).sum(axis=1)


def set_continuous(estimator, on: bool = True) -> bool:
    """Put every estimator inside `estimator` that has a continuous mode (`oe`: no swing
    boundaries, a contact held until the leg is free again) into it, or out of it; through a
    per-leg router (`estimators`) and a guard (`inner`). Whether any had one."""
    found = False
    for e in getattr(estimator, "estimators", ()):
        found = set_continuous(e, on) or found
    inner = getattr(estimator, "inner", None)
    if inner is not None:
        found = set_continuous(inner, on) or found
    if hasattr(estimator, "continuous"):
        estimator.continuous = on
        found = True
    return found


def replay(estimator: ContactEstimator, log: JointLog, leg: str, *, restart_every: int | None = None,
           restart_rows=(), sum_threshold: float | None = None) -> Replay:
    """Run `estimator` over the rows of one leg's log (see the module docstring). Swings start
    at each segment's first row, every `restart_every` rows after it, and at `restart_rows`.
    `sum_threshold`: decide by the seed's rule, sum_j |error_j| > threshold (section 5.9),
    instead of the estimator's own decision. An estimator in its continuous mode
    (`set_continuous`) takes each segment as one long trajectory."""
    if tuple(log.joints) != JOINT_NAMES:
        raise ValueError(f"a leg estimator needs joints {','.join(JOINT_NAMES)}; the log has {','.join(log.joints)}")
    if len(log.legs()) > 1:
        raise ValueError("the log interleaves several legs; select one leg first")
    i = LEG_NAMES.index(leg)
    n = len(log)
    starts = swing_starts(log, restart_every, restart_rows)
    expected, error = log.meas.copy(), np.zeros((n, 3))
    own = np.zeros(n, dtype=bool)
    for k in range(n):
        if starts[k]:
            estimator.start_swing(i, log.meas[k], log.set[k])
            continue
        est = estimator.update(i, log.set[k - 1], log.meas[k], True)
        expected[k], error[k], own[k] = est.expected, est.error, est.contact
    flag = own if sum_threshold is None else (np.abs(error).sum(axis=1) > sum_threshold) & ~starts
    return Replay(expected, error, flag)


def swing_starts(log: JointLog, restart_every: int | None = None, restart_rows=()) -> np.ndarray:
    """(N,) bool: the rows where a swing (re)starts."""
    starts = np.zeros(len(log), dtype=bool)
    for a, b in log.segment_bounds():
        starts[a : b : restart_every or max(b - a, 1)] = True
    rows = np.asarray(list(restart_rows), dtype=int)
    starts[rows[(rows >= 0) & (rows < len(log))]] = True
    return starts


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end] (inclusive) of the runs of True."""
    m = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1).tolist(), (np.flatnonzero(d == -1) - 1).tolist()))


def contact_events(truth: np.ndarray, merge_gap: int = MERGE_GAP) -> list[tuple[int, int]]:
    merged: list[list[int]] = []
    for s, e in runs(truth):
        if merged and s - merged[-1][1] - 1 < merge_gap:
            merged[-1][1] = e
        else:
            merged.append([s, e])
    return [(s, e) for s, e in merged]


def score(flag: np.ndarray, truth: np.ndarray, *, within: int = WITHIN_TICKS, grace: int = GRACE_TICKS,
          merge_gap: int = MERGE_GAP) -> dict:
    flag, truth = np.asarray(flag, dtype=bool), np.asarray(truth, dtype=bool)
    n = len(flag)
    events = contact_events(truth, merge_gap)
    covered = np.zeros(n, dtype=bool)
    latencies: list[int] = []
    for s, e in events:
        window = slice(s, min(n, e + grace + 1))
        covered[window] = True
        hits = np.flatnonzero(flag[window])
        if len(hits):
            latencies.append(int(hits[0]))
    false_runs = [(s, e) for s, e in runs(flag) if not covered[s : e + 1].any()]
    free = ~covered
    lat = np.array(latencies)
    return {
        "rows": n,
        "contact_rows": int(truth.sum()),
        "events": len(events),
        "detected": len(latencies),
        "recall": len(latencies) / len(events) if events else None,
        "detected_within": within,
        "recall_within": float(np.sum(lat <= within) / len(events)) if events else None,
        "latency_ticks": {
            "median": float(np.median(lat)) if len(lat) else None,
            "p95": float(np.percentile(lat, 95)) if len(lat) else None,
            "max": int(lat.max()) if len(lat) else None,
        },
        "sustained_recall": float(flag[truth].mean()) if truth.any() else None,
        "false_alarms": len(false_runs),
        "false_alarm_rows": int(flag[free].sum()),
        "contact_free_rows": int(free.sum()),
        "event_rows": [[int(s), int(e)] for s, e in events],
    }


def episodes(flag: np.ndarray, truth: np.ndarray, *, grace: int = GRACE_TICKS,
             merge_gap: int = MERGE_GAP) -> list[dict]:
    """Per contact episode (an event of `score`): its rows [start, end], `latency` (first flag
    from its first row to `grace` rows past its last, minus its first row; None: missed) and
    `release` (rows still flagged after its last row before the first unflagged one; None: the
    log ends flagged or in contact)."""
    flag, truth = np.asarray(flag, dtype=bool), np.asarray(truth, dtype=bool)
    n = len(flag)
    out = []
    for s, e in contact_events(truth, merge_gap):
        hits = np.flatnonzero(flag[s : min(n, e + grace + 1)])
        off = np.flatnonzero(~flag[e + 1 :])
        out.append({"rows": [int(s), int(e)], "latency": int(hits[0]) if len(hits) else None,
                    "release": int(off[0]) if len(off) and len(hits) else None})
    return out


def free_rows_flagged(flag: np.ndarray, truth: np.ndarray) -> dict:
    """Flags on the rows where the leg touched nothing, counted every one (no grace after an
    episode: the release lag counts here), next to `score`'s false_alarm_rows (which leaves out
    the `grace` rows after each episode)."""
    flag, truth = np.asarray(flag, dtype=bool), np.asarray(truth, dtype=bool)
    free = ~truth
    return {"free_rows": int(free.sum()), "flagged": int(flag[free].sum()),
            "fraction": float(flag[free].mean()) if free.any() else None}
