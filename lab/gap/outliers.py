"""Spikes in a log's measured positions: found, counted, and left out of the gap and the fit (pure).

A spike is a short excursion (one sample, or two in a row) far from both neighbours, judged
against the log's own motion in two ways, so no threshold in radians is tuned on one file:

* globally, against a robust scale of the log's curvature: the excursion from the line
  through the neighbours beyond SPIKE_SIGMAS x 1.4826 x MAD of the second difference over the
  run (a median: the spikes themselves barely move it), and beyond FLOOR_QUANTA sensor quanta
  (a quantised reading at rest has a MAD of zero, and flipping one tick is not a spike);
* locally, against the motion around it: the jump into and out of the excursion must both be
  LOCAL_RATIO times the largest step just outside it (and across it). The tip of a loose
  joint's limit cycle or a stop hit at speed curves as sharply as a small spike, but the steps
  around it are as large as the excursion; a glitch sits in still or slow motion around it.

Runs between time gaps are searched separately (a gap is not a spike). The STS servo line's
known glitch (-pi for one sample) is the case this was built for; a reading stuck for many
samples is not a spike and is not found here.

`find_spikes(log, resolution)` gives an (N, J) mask; `repaired(log, mask)` the log with the
flagged readings replaced by the line through their valid neighbours, which the plant uses
only as replay input (start state, history): `masked_segments` marks them invalid, so no gap
and no fit ever scores them (lab/gap/fit.py `residuals`, `valid_mask`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lab.gap.plant import Segment
from lab.logio import JointLog

SPIKE_SIGMAS = 8.0  # robust standard deviations of the run's second difference
FLOOR_QUANTA = 4.0  # an excursion of fewer sensor quanta is never a spike
LOCAL_RATIO = 4.0  # jumps into and out of it vs the largest step just outside it
MAX_WIDTH = 2  # samples in a row one spike may cover
MIN_RUN = 6  # shorter runs are not searched
PASSES = 3  # search again after repairing (a spike beside a spike)
MAD_SCALE = 1.4826  # MAD -> standard deviation for normal data
SHOW_TIMES = 8  # spike times a warning lists


@dataclass(frozen=True, eq=False)
class MaskedSegment(Segment):
    """A replay segment whose `valid` (n, J) marks the readings any score may use (False: a
    spike, its `meas` there repaired for the replay's start state only)."""

    valid: np.ndarray | None = None


def robust_sigma(x: np.ndarray) -> float:
    """1.4826 x the median absolute deviation from the median (0 for an empty array)."""
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return 0.0
    return float(MAD_SCALE * np.median(np.abs(x - np.median(x))))


def spikes_1d(x: np.ndarray, resolution: float = 0.0) -> np.ndarray:
    """Boolean mask of the spike samples of one contiguous signal (module doc)."""
    x = np.asarray(x, dtype=float)
    n = len(x)
    flagged = np.zeros(n, dtype=bool)
    if n < MIN_RUN:
        return flagged
    work = x.copy()
    quantum = max(float(resolution), 0.0)
    for _ in range(PASSES):
        new = _one_pass(work, quantum) & ~flagged
        if not new.any():
            break
        flagged |= new
        work = _fill(x, flagged)
    return flagged


def _one_pass(x: np.ndarray, quantum: float) -> np.ndarray:
    n = len(x)
    e = x[1:-1] - 0.5 * (x[:-2] + x[2:])  # excursion from the neighbours' line, rows 1..n-2
    scale = max(SPIKE_SIGMAS * robust_sigma(e), FLOOR_QUANTA * quantum, 1e-12 * (1.0 + float(np.max(np.abs(x)))))
    step_floor = max(quantum, 1e-12)
    # the motion around a sample from a 5-point running median, which one or two spikes side by
    # side do not move (so a spike beside a spike still stands out from real motion)
    d = np.abs(np.diff(_running_median(x, 2 * MAX_WIDTH + 1)))  # d[i] ~ |x[i+1] - x[i]|
    out = np.zeros(n, dtype=bool)
    for w in range(1, MAX_WIDTH + 1):
        # interior excursions x[k..k+w-1] between anchors a = k-1 and b = k+w
        ks = np.arange(1, n - w)
        if len(ks) == 0:
            continue
        a, b = ks - 1, ks + w
        xa, xb = x[a], x[b]
        devs = np.stack([x[ks + i] - (xa + (xb - xa) * (i + 1) / (w + 1)) for i in range(w)])
        same = np.all(np.sign(devs) == np.sign(devs[0]), axis=0) & (devs[0] != 0)
        small = np.min(np.abs(devs), axis=0)
        jump_in, jump_out = np.abs(x[ks] - xa), np.abs(x[ks + w - 1] - xb)
        outside = np.maximum(np.where(a >= 1, d[np.maximum(a - 1, 0)], 0.0),
                             np.where(b <= n - 2, d[np.minimum(b, n - 2)], 0.0))
        across = np.abs(xb - xa) / (w + 1)
        local = np.maximum(np.maximum(outside, across), step_floor)
        if w > 1:  # the samples of a wide excursion sit together, apart from the anchors
            inner = np.max(np.abs(np.diff(np.stack([x[ks + i] for i in range(w)]), axis=0)), axis=0)
            together = inner * LOCAL_RATIO <= np.minimum(jump_in, jump_out)
        else:
            together = True
        hit = (same & (small > scale) & (np.minimum(jump_in, jump_out) > LOCAL_RATIO * local) & together)
        for i in range(w):
            out[ks[hit] + i] = True
    # the first (last) w samples: against the line through the next (previous) two
    for w in range(1, MAX_WIDTH + 1):
        if n < w + 3:
            break
        for ends, p, q, r in ((range(w), w, w + 1, w + 2), (range(n - w, n), n - 1 - w, n - 2 - w, n - 3 - w)):
            ends = list(ends)
            devs = [x[k] - (x[p] + (x[p] - x[q]) * abs(k - p)) for k in ends]
            jump = min(abs(x[k] - x[p]) for k in ends)
            inner = max(abs(x[a] - x[b]) for a, b in zip(ends, ends[1:])) if w > 1 else 0.0
            local = max(d[min(p, q)], d[min(q, r)], step_floor)
            if (all(np.sign(d) == np.sign(devs[0]) != 0 for d in devs) and min(map(abs, devs)) > scale
                    and jump > LOCAL_RATIO * local and inner * LOCAL_RATIO <= jump):
                out[ends] = True
    return out


def _running_median(x: np.ndarray, width: int) -> np.ndarray:
    """Median over `width` samples centred on each (the ends padded with the end samples)."""
    h = width // 2
    padded = np.r_[np.full(h, x[0]), x, np.full(h, x[-1])]
    return np.median(np.lib.stride_tricks.sliding_window_view(padded, width), axis=1)


def _fill(x: np.ndarray, bad: np.ndarray) -> np.ndarray:
    """x with the `bad` samples on the line through the nearest good ones (held at the ends)."""
    if not bad.any() or bad.all():
        return x.copy()
    idx = np.arange(len(x))
    good = ~bad
    out = x.copy()
    out[bad] = np.interp(idx[bad], idx[good], x[good])
    return out


def find_spikes(log: JointLog, resolution: float = 0.0) -> np.ndarray:
    """(N, J) mask of the spike readings of `log.meas`, each run between time gaps searched
    on its own."""
    mask = np.zeros(log.meas.shape, dtype=bool)
    for a, b in log.segment_bounds():
        for j in range(log.meas.shape[1]):
            mask[a:b, j] = spikes_1d(log.meas[a:b, j], resolution)
    return mask


def repaired(log: JointLog, mask: np.ndarray) -> JointLog:
    """`log` with the masked readings on the line through their valid neighbours (per run and
    joint); the same `set` array (plants may recognise a log's segments by it)."""
    if not mask.any():
        return log
    meas = log.meas.copy()
    for a, b in log.segment_bounds():
        for j in range(meas.shape[1]):
            if mask[a:b, j].any():
                meas[a:b, j] = _fill(log.meas[a:b, j], mask[a:b, j])
    return JointLog(dict(log.meta), log.t, log.leg, log.joints, log.set, meas, log.contact)


def masked_segments(segments: list[Segment], mask: np.ndarray) -> list[Segment]:
    """The segments of a log (made by lab.gap.segments.make_segments, which puts each one's
    first row in info["row"]) with `valid` = not masked; unchanged where nothing is masked."""
    if not mask.any():
        return list(segments)
    out = []
    for s in segments:
        row = int(s.info["row"])
        valid = ~mask[row:row + len(s)]
        out.append(MaskedSegment(s.set, s.meas, s.t0, s.info, s.before_set, s.before_meas, valid=valid)
                   if not valid.all() else s)
    return out


def summary(log: JointLog, mask: np.ndarray, name: str) -> dict:
    """The JSON record of one log's spikes: count per joint, total, and their times."""
    per_joint = {j: int(mask[:, i].sum()) for i, j in enumerate(log.joints)}
    rows = np.flatnonzero(mask.any(axis=1))
    return {"log": name, "per_joint": per_joint, "total": int(mask.sum()), "rows": len(rows),
            "t": [float(log.t[i]) for i in rows[:SHOW_TIMES * 4]]}


def warning(record: dict) -> str | None:
    """The report's warning line for one log's spikes (None without any)."""
    if not record["total"]:
        return None
    joints = ", ".join(f"meas_{j} {n}" for j, n in record["per_joint"].items() if n)
    times = ", ".join(f"{t:.3f}" for t in record["t"][:SHOW_TIMES]) + (" ..." if record["rows"] > SHOW_TIMES else "")
    return (f"{record['log']}: {record['total']} spike reading(s) ({joints}) at t = {times} s: "
            "left out of the gap and the fit")
