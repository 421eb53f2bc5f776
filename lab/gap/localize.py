"""Where the replay disagrees: residual by joint, by motion regime and a lag estimate (pure).

Regimes are read from the commanded motion (the one input the simulator shares with the
robot), per joint and row: ascending / descending (commanded velocity beyond STILL), velocity
bands, reversals (the commanded direction flips within REVERSAL_WINDOW rows), static hold
(commanded velocity below STILL for HOLD_ROWS rows) and, where the plant offers a gravity load
(`gravity_load(q) -> (n, J)` N*m), high vs low load (split at the median |load|).
"""
from __future__ import annotations

import numpy as np

from lab.gap.fit import residuals, valid_mask
from lab.gap.plant import Plant, Segment

STILL = 0.02  # rad/s
BANDS = ((0.02, 0.2), (0.2, 0.6), (0.6, np.inf))  # rad/s
REVERSAL_WINDOW = 5
HOLD_ROWS = 10
MAX_LAG = 10  # rows


def _rms(r: np.ndarray, mask: np.ndarray, least: int = 10) -> float | None:
    return float(np.sqrt(np.mean(r[mask] ** 2))) if mask.sum() >= least else None


def regime_masks(seg: Segment, period: float, load: np.ndarray | None = None,
                 load_split: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """(n-1, J) boolean masks for rows 1.. of a segment (the rows residuals cover)."""
    v = np.gradient(seg.set, period, axis=0)[:-1]  # velocity commanded before each scored row
    n = len(v)
    moving = np.abs(v) > STILL
    sgn = np.sign(v) * moving
    masks = {"ascending": v > STILL, "descending": v < -STILL}
    for lo, hi in BANDS:
        name = f"speed {lo:g}-{hi:g} rad/s" if np.isfinite(hi) else f"speed > {lo:g} rad/s"
        masks[name] = (np.abs(v) >= lo) & (np.abs(v) < hi)
    rev = np.zeros_like(moving)
    for j in range(v.shape[1]):
        nz = np.flatnonzero(sgn[:, j])
        flips = nz[1:][sgn[nz[1:], j] != sgn[nz[:-1], j]]
        for k in flips:
            rev[max(0, k - REVERSAL_WINDOW):min(n, k + REVERSAL_WINDOW + 1), j] = True
    masks["reversal"] = rev
    still = ~moving
    hold = np.zeros_like(still)
    for j in range(v.shape[1]):
        run = 0
        for k in range(n):
            run = run + 1 if still[k, j] else 0
            if run >= HOLD_ROWS:
                hold[k, j] = True
    masks["static hold"] = hold
    if load is not None and load_split is not None:
        a = np.abs(load[1:])
        masks["gravity load high"] = a >= load_split
        masks["gravity load low"] = a < load_split
    return masks


def localize(plant: Plant, segments: list[Segment], sims: list[np.ndarray]) -> dict:
    """Table of residual RMS (rad) per joint: overall, per regime, and the lag estimate."""
    joints = plant.joints
    period = plant.period
    load_fn = getattr(plant, "gravity_load", None)
    loads = [load_fn(s.meas) for s in segments] if load_fn else None
    split = np.median(np.abs(np.concatenate(loads)), axis=0) if loads else None
    r_all = residuals(sims, segments)
    valid = valid_mask(segments)
    valid = np.ones(r_all.shape, dtype=bool) if valid is None else valid  # spikes are not scored
    masks: dict[str, list[np.ndarray]] = {}
    for i, s in enumerate(segments):
        for name, m in regime_masks(s, period, loads[i] if loads else None, split).items():
            masks.setdefault(name, []).append(m)
    regimes = []
    for name, ms in masks.items():
        m = np.concatenate(ms)
        regimes.append({"regime": name, "share": [float(m[:, j].mean()) for j in range(len(joints))],
                        "rmse": [_rms(r_all[:, j], m[:, j] & valid[:, j]) for j in range(len(joints))]})
    return {
        "joints": list(joints),
        "rmse": [_rms(r_all[:, j], valid[:, j], 1) or 0.0 for j in range(len(joints))],
        "regimes": regimes,
        "lag": [lag_estimate([s.meas[:, j] for s in segments], [p[:, j] for p in sims], period)
                for j in range(len(joints))],
    }


def lag_estimate(measured: list[np.ndarray], simulated: list[np.ndarray], period: float) -> dict:
    """Rows by which the measurement trails the simulation: the shift maximising the
    cross-correlation of their velocities (positive = the robot is late)."""
    dm = [np.diff(m) for m in measured]
    ds = [np.diff(s) for s in simulated]
    best, best_c = 0, -np.inf
    for lag in range(-MAX_LAG, MAX_LAG + 1):
        num = den_a = den_b = 0.0
        for a, b in zip(dm, ds):
            if len(a) <= abs(lag) + 2:
                continue
            x, y = (a[lag:], b[:len(b) - lag]) if lag >= 0 else (a[:lag], b[-lag:])
            num += float(np.dot(x, y))
            den_a += float(np.dot(x, x))
            den_b += float(np.dot(y, y))
        c = num / np.sqrt(den_a * den_b) if den_a > 0 and den_b > 0 else -np.inf
        if c > best_c:
            best, best_c = lag, c
    return {"rows": best, "seconds": best * period, "correlation": None if not np.isfinite(best_c) else best_c}
