"""Free-run replay segments of a log and the fit / held-out split (pure)."""
from __future__ import annotations

import numpy as np

from lab.gap.plant import Segment
from lab.logio import JointLog

SEGMENT_LENGTH = 100  # rows (1 s at 100 Hz): long enough to show lag, drift and sag, short enough to stay bounded
MIN_SEGMENT = 30  # rows; a shorter run between time gaps is not replayed
HELD_OUT_EVERY = 3  # every third segment is held out
HISTORY = 30  # rows before a segment it carries (0.3 s: a few backlash tooth contacts) for hidden start state


def make_segments(log: JointLog, length: int = SEGMENT_LENGTH, min_length: int = MIN_SEGMENT,
                  history: int = HISTORY) -> list[Segment]:
    """Windows of `length` consecutive rows; runs are cut at time gaps (JointLog.segment_bounds)
    so no replay spans a gap; a run's tail shorter than `min_length` is dropped. Each carries
    the log header and its first row in `info`, and up to `history` rows before it from the
    same run (`before_set`/`before_meas`)."""
    out = []
    for a, b in log.segment_bounds():
        for s in range(a, b, length):
            e = min(s + length, b)
            if e - s >= min_length:
                h = max(a, s - history)
                out.append(Segment(log.set[s:e], log.meas[s:e], float(log.t[s]), {**log.meta, "row": str(s)},
                                   log.set[h:s], log.meas[h:s]))
    return out


def split(segments: list[Segment], every: int = HELD_OUT_EVERY) -> tuple[list[Segment], list[Segment]]:
    """(fit, held_out): interleaved, so both parts cover the whole log's motions; the held-out
    segments are never seen by any fit."""
    fit = [s for i, s in enumerate(segments) if i % every != every - 1]
    held = [s for i, s in enumerate(segments) if i % every == every - 1]
    return fit, held


def subsample(segments: list[Segment], limit: int) -> list[Segment]:
    """At most `limit` segments spread evenly over the list (bounds the fit's cost)."""
    if len(segments) <= limit:
        return list(segments)
    idx = np.unique(np.linspace(0, len(segments) - 1, limit).round().astype(int))
    return [segments[i] for i in idx]
