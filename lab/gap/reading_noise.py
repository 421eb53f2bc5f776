"""The reading's own noise, measured where the joint rests: a part of the gap no effect explains.

At rest (the joint's set-point constant) a reading is the shaft's angle plus the sensor's noise,
quantised to the resolution q. Where the shaft is still (past the first SETTLE_ROWS rows of a
rest, in windows whose two ends read within a quantum), consecutive first differences of a
white noise that dithers the quantiser have mean product -(sigma^2 + q^2/12), and a noiseless
reading of a still shaft has 0, so

    sigma^2 = max(-mean(d[k] d[k+1]) - q^2 / 12, 0).

Motion makes consecutive differences alike (a positive product), so what the window test lets
through of a creep or a ring lowers the estimate, and noise too small to dither reads low too:
the estimate errs towards discounting less. Readings flagged as spikes (lab/gap/outliers.py)
are left out. Fewer than MIN_REST_ROWS difference pairs at rest give no estimate (None:
nothing is discounted). Why and how it was checked: docs/design/gap-verdict.md, "The
reading's noise".
"""
from __future__ import annotations

import math

import numpy as np

from lab.logio import JointLog

SETTLE_ROWS = 10  # rows of a rest left out at its start: the shaft is still settling
WINDOW = 20  # rows of a rest judged at once: kept only if the shaft did not creep
EDGE = 5  # rows at either end of a window whose medians tell a creep
MIN_REST_ROWS = 100  # difference pairs at rest below which a joint's noise is not estimated
METHOD = (f"consecutive first differences of the reading in windows of {WINDOW} rows where the set-point "
          f"rests (past its first {SETTLE_ROWS} rows) and the reading's ends differ by at most a tick: "
          "sigma^2 = max(-mean(d[k] d[k+1]) - q^2 / 12, 0)")


def rest_differences(set_: np.ndarray, meas: np.ndarray, resolution: float,
                     valid: np.ndarray | None = None) -> np.ndarray:
    """(2, m) consecutive first differences (d[k+1], d[k]) of one joint's reading over one run
    (no time gap), from windows of WINDOW rows where the set-point rests (for more than
    SETTLE_ROWS rows; a still run cut into windows of WINDOW to 2 WINDOW rows) and the reading's
    medians over the window's first and last EDGE rows differ by at most one quantum (the shaft
    does not creep); every reading valid."""
    n = len(meas)
    out = [np.zeros((2, 0))]
    if n < WINDOW:
        return out[0]
    moved = np.r_[True, np.abs(np.diff(set_)) > 1e-12]  # the set-point differs from the row before
    start = np.maximum.accumulate(np.where(moved, np.arange(n), 0))  # where each row's rest began
    ok = (np.arange(n) - start) > SETTLE_ROWS
    if valid is not None:
        ok &= valid
    creep = resolution if resolution > 0 else 1e-3
    edges = np.flatnonzero(np.diff(np.r_[0, ok.astype(np.int8), 0]))  # starts and ends of still runs
    for a, b in zip(edges[::2], edges[1::2]):
        k = (b - a) // WINDOW  # the run in k windows of WINDOW to 2 WINDOW rows: every row used
        for lo, hi in zip(np.linspace(a, b, k + 1).astype(int)[:-1], np.linspace(a, b, k + 1).astype(int)[1:]):
            w = meas[lo:hi]
            if abs(float(np.median(w[-EDGE:]) - np.median(w[:EDGE]))) <= creep:
                d = np.diff(w)
                out.append(np.stack([d[1:], d[:-1]]))
    return np.concatenate(out, axis=1)


def reading_noise(log: JointLog, resolution: float, mask: np.ndarray | None = None) -> dict:
    """{"per_joint": sigma (rad) or None, "rest_rows": differences used, "method"} of `log`;
    `mask` (N, J) marks the readings to leave out (spikes)."""
    floor = resolution ** 2 / 12.0
    per_joint, rows = {}, {}
    for j, name in enumerate(log.joints):
        d = np.concatenate([rest_differences(log.set[a:b, j], log.meas[a:b, j], resolution,
                                             None if mask is None else ~mask[a:b, j])
                            for a, b in log.segment_bounds()] or [np.zeros((2, 0))], axis=1)
        rows[name] = int(d.shape[1])
        per_joint[name] = (math.sqrt(max(-float(np.mean(d[0] * d[1])) - floor, 0.0))
                           if d.shape[1] >= MIN_REST_ROWS else None)
    return {"per_joint": per_joint, "rest_rows": rows, "method": METHOD}


def noise_variance(record: dict | None, joints) -> np.ndarray:
    """Per joint of `joints`, the noise variance (rad^2) a gap takes out: 0 where none is known."""
    per = (record or {}).get("per_joint") or {}
    return np.array([(per.get(j) or 0.0) ** 2 for j in joints])
