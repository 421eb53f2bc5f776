"""The step response of a position trace: overshoot, 10-90 % rise, peak time, settled value.

One function, `measure_step(t, x)`, for a real recording (irregular samples of integer ticks)
and for a simulated one (the servo model's potentiometer reading every 1 ms), so the two are
measured the same way. `x` is in any unit (ticks here); `t` in seconds, increasing.

Definitions (the why: docs/design/ax12-calibration.md, "The measurement"):

* rest: the samples more than REST_GUARD s before the trace first leaves its start by 10 % of
  the way to its end (the guard keeps the first, slow samples of the motion out); `initial` =
  their median; the rest band = the largest deviation from `initial` among the last REST_TAIL
  of them (a real servo's reading flickers by a tick at rest; a model's does not).
* departure: the midpoint between the last sample within the rest band and the next one (which
  left it). On a 1 ms trace it is the tick the reading first changes; on a ~60 Hz recording it
  is only known to +-half a sample interval (8-16 ms).
* motion start: a servo at full drive from rest speeds up as a first-order system, so the
  start of the rise, from rest to START_FIT_TO of the step, is fitted by
  y = s (t - t0) - s tau (1 - exp(-(t - t0) / tau)) for t > t0 (0 before): t0 is the motion
  start, tau the speed-up time constant, s the speed it tends to. The fit uses every sample of
  the rise, so the start is known to a few ms even at 60 Hz with jittery time stamps, where
  the departure is not; on a model trace t0 is the instant its goal changed, to a fraction of
  a ms. All times below are after the motion start.
* settled: the median of the samples from SETTLE_AFTER s after the motion start on;
  step = settled - initial (the goal is not needed: it is often not logged).
* peak: the extreme sample in the step's direction within PEAK_WINDOW s of the motion start;
  the peak time is the middle of the run of consecutive samples at that value (a quantised
  reading sits on its peak for several samples). overshoot = (peak - settled) / step, in %.
* trough: the opposite extreme after the peak, within the same window, timed the same way;
  undershoot = (settled - trough) / step, in % (0 if the trace never comes back past settled).
* rise: the 10 % and 90 % crossings of initial + f * step, linearly interpolated between the
  samples that bracket the first crossing; rise = t90 - t10.
* slew: the speed of a least-squares line through the samples between 20 % and 80 % of the step.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

REST_TAIL = 20  # rest samples that set the rest band
REST_GUARD = 0.2  # s before the 10 % crossing that are not taken as rest
LEAVE_FRACTION = 0.10  # the motion is found where the trace has covered this share of the way
START_FIT_TO = 0.5  # share of the step up to which the first-order start is fitted
START_BEFORE = 0.05  # s: the start may lie this far before the last sample at rest
SETTLE_AFTER = 1.0  # s after the motion start: from here on the trace is settled
PEAK_WINDOW = 1.0  # s after the motion start within which the peak is looked for
MIN_SETTLED_SAMPLES = 3


class StepResponseError(ValueError):
    """A trace without a measurable step; str() says what is missing."""


@dataclass(frozen=True)
class StepResponse:
    initial: float  # rest value before the motion (median)
    rest_band: float  # largest deviation from `initial` at rest, same unit
    settled: float  # final value (median after SETTLE_AFTER)
    step: float  # settled - initial
    motion_start: float  # s, in the trace's own time (the first-order fit's t0)
    departure: float  # s after the motion start: where the reading left the rest band
    start_tau: float  # s, the first-order speed-up time constant of the start fit
    peak: float  # the extreme sample value
    peak_time: float  # s after the motion start
    overshoot_pct: float  # (peak - settled) / step * 100
    trough_time: float  # s after the motion start: the first undershoot's extreme, after the peak
    undershoot_pct: float  # (settled - trough) / step * 100, >= 0
    t10: float  # s after the motion start
    t90: float  # s after the motion start
    rise_10_90: float  # s
    slew: float  # unit per s between 20 % and 80 % of the step

    def to_dict(self) -> dict:
        return {k: float(v) for k, v in asdict(self).items()}


def _crossing(t: np.ndarray, y: np.ndarray, level: float, start: int) -> float:
    """Time of the first crossing of `level` (rising in y) at or after index `start`, linearly
    interpolated between the bracketing samples."""
    above = np.flatnonzero(y[start:] >= level)
    if above.size == 0:
        raise StepResponseError(f"the trace never reaches {level:g}")
    i = start + int(above[0])
    if i == 0 or y[i] == y[i - 1]:
        return float(t[i])
    return float(t[i - 1] + (level - y[i - 1]) / (y[i] - y[i - 1]) * (t[i] - t[i - 1]))


def first_order_rise(t, t0: float, tau: float, speed: float) -> np.ndarray:
    """Position of a first-order speed-up from rest at t0 toward `speed` (time constant tau)."""
    u = np.maximum(np.asarray(t, dtype=float) - t0, 0.0)
    return speed * (u - tau * -np.expm1(-u / tau))


def _fit_start(t: np.ndarray, y: np.ndarray, i_rest: int, step: float) -> tuple[float, float]:
    """(t0, tau) of the first-order rise fitted to y (rising from 0) from a few samples before
    `i_rest` to START_FIT_TO of the step."""
    from scipy.optimize import least_squares

    reach = np.flatnonzero(y >= START_FIT_TO * step)
    end = int(reach[0]) + 1 if reach.size else len(y)
    begin = max(0, i_rest - 3)
    tt, yy = t[begin:end], y[begin:end]
    t_last_rest, t_moved = t[i_rest], t[i_rest + 1]
    # speed guess from the samples past a quarter of the fitted range
    upper = yy >= 0.25 * START_FIT_TO * step
    speed0 = float(np.polyfit(tt[upper], yy[upper], 1)[0]) if upper.sum() >= 2 else step / max(tt[-1] - tt[0], 1e-3)
    speed0 = max(speed0, 1e-9)
    lo = np.array([t_last_rest - START_BEFORE, 1e-4, 0.2 * speed0])
    hi = np.array([t_moved, 0.5, 5.0 * speed0])
    x0 = np.clip(np.array([0.5 * (t_last_rest + t_moved), 0.02, speed0]), lo + 1e-12, hi - 1e-12)
    scale = np.array([0.01, 0.01, speed0])
    res = least_squares(lambda p: first_order_rise(tt, *p) - yy, x0, bounds=(lo, hi), x_scale=scale)
    return float(res.x[0]), float(res.x[1])


def measure_step(t, x) -> StepResponse:
    """The step response of the trace (t s increasing, x any unit); see the module docstring.
    Raises StepResponseError for a trace without rest, motion or settled part."""
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    if t.shape != x.shape or t.ndim != 1:
        raise StepResponseError(f"t and x must be 1-D of one length, got {t.shape} and {x.shape}")
    if len(t) < 5:
        raise StepResponseError(f"{len(t)} samples are too few for a step response")
    if np.any(np.diff(t) <= 0):
        raise StepResponseError("the sample times do not increase")
    end = float(np.median(x[-max(MIN_SETTLED_SAMPLES, len(x) // 10):]))
    way = end - x[0]
    if abs(way) <= 0:
        raise StepResponseError("the trace does not move (it ends where it starts)")
    sign = 1.0 if way > 0 else -1.0
    left = np.flatnonzero(sign * (x - x[0]) > LEAVE_FRACTION * abs(way))
    if left.size == 0 or left[0] == 0:
        raise StepResponseError("no rest before the motion (the trace starts moving at its first sample)")
    i_leave = int(left[0])
    rest = x[t < t[i_leave] - REST_GUARD]
    if rest.size == 0:
        raise StepResponseError(f"no rest before the motion (the trace must hold still for more than "
                                f"{REST_GUARD:g} s before it moves)")
    initial = float(np.median(rest))
    band = float(np.max(np.abs(rest[-REST_TAIL:] - initial)))
    s = sign * (x - initial)  # rising from 0
    inside = np.flatnonzero(s[:i_leave] <= band)
    if inside.size == 0:
        raise StepResponseError("no sample at rest before the motion")
    i_rest = int(inside[-1])  # the last sample at rest; the next one has left
    departure = 0.5 * (t[i_rest] + t[i_rest + 1])

    late = t >= departure + SETTLE_AFTER
    if late.sum() < MIN_SETTLED_SAMPLES:
        raise StepResponseError(f"the trace ends less than {SETTLE_AFTER:g} s after the motion starts; "
                                "it has no settled part")
    settled = float(np.median(x[late]))
    step = settled - initial
    a = abs(step)
    if a <= band:
        raise StepResponseError("the trace settles where it started")
    s = sign * (x - initial)
    start, tau = _fit_start(t, s, i_rest, a)

    window = np.flatnonzero((t >= start) & (t <= start + PEAK_WINDOW))
    i_peak = int(window[np.argmax(s[window])])
    j = i_peak
    while j + 1 < len(s) and s[j + 1] == s[i_peak]:
        j += 1
    peak_time = 0.5 * (t[i_peak] + t[j]) - start
    peak = float(x[i_peak])
    after = window[window > j]
    if after.size:
        i_low = int(after[np.argmin(s[after])])
        k = i_low
        while k + 1 < len(s) and s[k + 1] == s[i_low]:
            k += 1
        trough_time, undershoot = 0.5 * (t[i_low] + t[k]) - start, max(0.0, float(100 * (a - s[i_low]) / a))
    else:
        trough_time, undershoot = float("nan"), 0.0
    t10 = _crossing(t, s, 0.1 * a, i_rest) - start
    t90 = _crossing(t, s, 0.9 * a, i_rest) - start
    mid = (s >= 0.2 * a) & (s <= 0.8 * a) & (np.arange(len(s)) <= i_peak)
    slew = float(np.polyfit(t[mid], s[mid], 1)[0]) if mid.sum() >= 2 else float("nan")
    return StepResponse(
        initial=initial, rest_band=band, settled=settled, step=step, motion_start=start,
        departure=float(departure - start), start_tau=tau, peak=peak, peak_time=float(peak_time),
        overshoot_pct=float(100.0 * sign * (peak - settled) / a), trough_time=float(trough_time),
        undershoot_pct=undershoot, t10=t10, t90=t90, rise_10_90=t90 - t10, slew=slew,
    )
