"""Cartesian foot trajectories: swing shapes as polylines, resampled per control tick.

The seed thesis interpolates the foot in Cartesian space with a fixed step (0.4 mm for its
datasets) and converts each sample with IK; joint-space steps then vary slightly, which is what
the robot really executes. Shapes are built as waypoint polylines (curves as fine polylines) and
resampled at equal arc length, either by step length or by duration.
"""
from __future__ import annotations

import bisect
import math
from array import array
from dataclasses import dataclass, field
from enum import Enum

import numpy as np


def polyline_length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def _resample(points: np.ndarray, n_segments: int) -> np.ndarray:
    """n_segments + 1 points at equal arc length along the polyline, both ends included."""
    points = np.asarray(points, dtype=float)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    if total <= 0.0 or n_segments < 1:
        return np.repeat(points[-1:], max(n_segments, 0) + 1, axis=0)
    s = np.linspace(0.0, total, n_segments + 1)
    return np.stack([np.interp(s, cum, points[:, k]) for k in range(points.shape[1])], axis=1)


def interpolate_by_step(points: np.ndarray, step: float) -> np.ndarray:
    """Samples no more than `step` apart along the path (the seed's fixed Cartesian step)."""
    if not step > 0:
        raise ValueError(f"interpolation step must be > 0, got {step}")
    n = max(1, math.ceil(polyline_length(points) / step - 1e-9))
    return _resample(points, n)


def interpolate_by_duration(points: np.ndarray, duration: float, dt: float) -> np.ndarray:
    """Samples at every dt of a constant-speed traversal taking `duration` seconds."""
    if not (duration > 0 and dt > 0):
        raise ValueError(f"duration and dt must be > 0, got {duration}, {dt}")
    return _resample(points, max(1, round(duration / dt)))


def interpolate_by_density(points: np.ndarray, points_per_cm: float) -> np.ndarray:
    """Each segment of the polyline gets `points_per_cm` samples per cm (seed section 5.11.1)."""
    if not points_per_cm > 0:
        raise ValueError(f"points per cm must be > 0, got {points_per_cm}")
    out = [np.asarray(points[:1], dtype=float)]
    for a, b in zip(points[:-1], points[1:]):
        n = max(1, round(np.linalg.norm(b - a) * 100.0 * points_per_cm))
        out.append(_resample(np.stack([a, b]), n)[1:])
    return np.concatenate(out)


class SwingShape(str, Enum):
    TRIANGLE = "triangle"
    RECTANGLE = "rectangle"
    HALF_ELLIPSE = "half-ellipse"


@dataclass(frozen=True)
class SwingPath:
    """Sampled swing: foot positions per tick and where the contact check is active. `flat`
    and `checks` are the same as a flat float array (x, y, z of each sample in turn) and Python
    bools, what the control tick reads: no numpy call, and no object per sample for the garbage
    collector to trace while the swing lasts."""

    points: np.ndarray  # (N, 3), first sample is one step after the start point
    descending: np.ndarray  # (N,) bool: past the apex and moving down -> check for contact
    touchdown_index: int  # sample where the nominal foothold (expected ground) is reached
    flat: array = field(default=None, compare=False, repr=False)  # 3N floats
    checks: tuple = field(default=(), compare=False, repr=False)  # N bools

    def __post_init__(self):
        if self.flat is None:
            object.__setattr__(self, "flat", array("d", np.asarray(self.points, dtype=float).ravel().tolist()))
        if not self.checks:
            object.__setattr__(self, "checks", tuple(bool(d) for d in np.asarray(self.descending).tolist()))

    def __len__(self) -> int:
        return len(self.points)


def swing_waypoints(
    shape: SwingShape, start, end, *, height: float, depth: float, circumradius: float
) -> tuple[np.ndarray, int]:
    """Waypoints of a swing from `start` to the nominal foothold `end`, then `depth` below it.

    Returns (waypoints, index of the waypoint at the nominal foothold).
    * triangle: up to an apex above the midpoint, 1.5 * circumradius above the start (the seed's
      equilateral deployment triangle when the stride equals circumradius * sqrt 3), down to end;
    * rectangle: straight up by `height`, forward, straight down (the baseline controller);
    * half-ellipse: a half ellipse of semi-axes stride/2 and `height` in the vertical plane.
    """
    start = np.asarray(start, dtype=float)
    end = np.asarray(end, dtype=float)
    top = max(start[2], end[2])
    if shape is SwingShape.TRIANGLE:
        apex = (start + end) / 2.0
        apex[2] = top + 1.5 * circumradius
        pts = [start, apex, end]
    elif shape is SwingShape.RECTANGLE:
        pts = [start, np.array([*start[:2], top + height]), np.array([*end[:2], top + height]), end]
    elif shape is SwingShape.HALF_ELLIPSE:
        a = np.linspace(math.pi, 0.0, 33)
        frac = (1.0 + np.cos(a)) / 2.0  # 0 -> 1 along the chord
        chord = start[None, :] + frac[:, None] * (end - start)[None, :]
        # Lift so the apex is `height` above the higher end whatever the chord's slope.
        chord[:, 2] += np.sin(a) * (top + height - chord[:, 2])
        chord[0], chord[-1] = start, end
        pts = list(chord)
    else:  # pragma: no cover - Enum exhausts the cases
        raise ValueError(f"unknown swing shape {shape!r}")
    touchdown = len(pts) - 1
    if depth > 0:
        # Keep going in the direction of the descent (no corner at the expected ground, where the
        # contact check needs a steady motion) until `depth` below the foothold.
        d = pts[-1] - pts[-2]
        if d[2] < -1e-9:
            pts.append(end + d * (depth / -d[2]))
        else:
            pts.append(end - np.array([0.0, 0.0, depth]))
    return np.array(pts), touchdown


def _arclengths(rows: list) -> list[float]:
    """Cumulative arc length at each vertex of a polyline (rows of 3 floats), from 0."""
    cum = [0.0]
    for (ax, ay, az), (bx, by, bz) in zip(rows, rows[1:]):
        dx, dy, dz = bx - ax, by - ay, bz - az
        cum.append(cum[-1] + math.sqrt(dx * dx + dy * dy + dz * dz))
    return cum


def _corner_arclengths(rows: list, cum: list, angle: float) -> list[float]:
    """Arc lengths of the path start and of interior waypoints turning by more than `angle`."""
    corners = [0.0]
    prev = None
    for i in range(len(rows) - 1):
        d = [b - a for a, b in zip(rows[i], rows[i + 1])]
        n = math.sqrt(sum(c * c for c in d))
        if n <= 1e-12:
            continue
        u = [c / n for c in d]
        if prev is not None and math.acos(max(-1.0, min(1.0, sum(a * b for a, b in zip(prev, u))))) > angle:
            corners.append(cum[i])
        prev = u
    return corners


def _ramp_time(d: float, v0: float, step: float, ramp: float, accel: float) -> float:
    """Ticks to travel arc length d from a corner, leaving it at speed v0 and accelerating at
    `accel` up to the cruise `step`, which it reaches `ramp` from the corner."""
    dr = min(d, ramp)
    return (math.sqrt(v0 * v0 + 2.0 * accel * dr) - v0) / accel + max(d - ramp, 0.0) / step


class _RampedArclength:
    """The arc length reached t ticks into a path under the corner-ramped speed law of
    `sample_with_corner_ramps`, for t = 1, 2, ... in order, and how many ticks the path takes."""

    def __init__(self, corners: list[float], total: float, step: float, ramp: float, min_fraction: float):
        v0 = step * min_fraction
        accel = (step * step - v0 * v0) / (2.0 * ramp)
        self.v0, self.step, self.total = v0, step, total
        self.tau_r = (step - v0) / accel  # ticks of a ramp
        self.half_accel = 0.5 * accel
        # Piece p covers the ticks [start_p, start_p + length_p); in it, the arc length is
        # s = base_p + sign_p * D(tau), tau = tau0_p + rate_p * t, D the distance tau ticks past
        # a corner (the inverse of _ramp_time).
        self.start, self.base, self.sign, self.tau0, self.rate = [], [], [], [], []
        t = 0.0
        for j, c in enumerate(corners):
            before = c - (0.0 if j == 0 else (corners[j - 1] + c) / 2.0)
            after = (total if j + 1 == len(corners) else (c + corners[j + 1]) / 2.0) - c
            t_in = _ramp_time(before, v0, step, ramp, accel)
            self.start += [t, t + t_in]
            self.base += [c, c]
            self.sign += [-1.0, 1.0]
            self.tau0 += [t_in + t, -(t + t_in)]  # approaching: tau = t_in - (t - start); leaving: t - start
            self.rate += [-1.0, 1.0]
            t += t_in + _ramp_time(after, v0, step, ramp, accel)
        self.ticks = max(1, math.ceil(t - 1e-9))
        self._p = 0

    def at(self, tick: float) -> float:
        p, start = self._p, self.start
        while p + 1 < len(start) and start[p + 1] <= tick:
            p += 1
        self._p = p
        tau = self.tau0[p] + self.rate[p] * tick
        if tau < 0.0:
            tau = 0.0
        tau_r = self.tau_r
        tr = tau if tau < tau_r else tau_r
        d = tr * (self.v0 + self.half_accel * tr) + (tau - tau_r if tau > tau_r else 0.0) * self.step
        s = self.base[p] + self.sign[p] * d
        return s if s < self.total else self.total


class _FixedArclength:
    """The arc length at tick t of a constant-step traversal (no corner ramps)."""

    def __init__(self, total: float, step: float):
        self.total, self.step = total, step
        self.ticks = max(1, math.ceil(total / step - 1e-9))

    def at(self, tick: float) -> float:
        s = tick * self.step
        return s if s < self.total else self.total


def _arclength_law(rows: list, cum: list, step: float, ramp: float, min_fraction: float, corner_angle: float):
    if ramp > 0:
        return _RampedArclength(_corner_arclengths(rows, cum, corner_angle), cum[-1], step, ramp, min_fraction)
    return _FixedArclength(cum[-1], step)


def _point_at(s: float, cum: list, rows: list, last: int) -> tuple:
    """The polyline's point at arc length s: np.interp of each coordinate, to the bit (the same
    slope * (s - s_j) + p_j, a vertex's own value at a vertex, the ends beyond them)."""
    j = bisect.bisect_right(cum, s) - 1
    if j < 0:
        return tuple(rows[0])
    if j >= last:
        return tuple(rows[last])
    if cum[j] == s:
        return tuple(rows[j])
    (ax, ay, az), (bx, by, bz) = rows[j], rows[j + 1]
    ds, h = s - cum[j], cum[j + 1] - cum[j]
    return ((bx - ax) / h * ds + ax, (by - ay) / h * ds + ay, (bz - az) / h * ds + az)


def sample_rows_with_corner_ramps(rows: list, step: float, ramp: float, min_fraction: float = 0.25,
                                  corner_angle: float = math.radians(20.0)) -> list[tuple]:
    """`sample_with_corner_ramps` on rows of 3 floats, returning rows."""
    cum = _arclengths(rows)
    if cum[-1] <= 0.0:
        return [tuple(rows[-1])]
    law = _arclength_law(rows, cum, step, ramp, min_fraction, corner_angle)
    last = len(cum) - 1
    out = [_point_at(law.at(float(k)), cum, rows, last) for k in range(1, law.ticks)]
    out.append(tuple(rows[last]))  # the last sample is the path's end
    return out


def sample_with_corner_ramps(
    points: np.ndarray, step: float, ramp: float, min_fraction: float = 0.25,
    corner_angle: float = math.radians(20.0),
) -> np.ndarray:
    """Samples along the path, one per tick, `step` apart at cruise, slowing down into sharp
    corners.

    The speed follows v = sqrt(v0^2 + 2 a d) with d the arc length to the nearest corner (or the
    start), reaching the cruise step `ramp` metres away from it: the constant-acceleration ramps
    a servo can follow without the overshoot a velocity jump causes at the apex of a swing.
    Around each corner the path is two pieces where d shrinks, then grows, linearly (up to the
    midpoints between corners), so the time t(s) = integral of ds / v(s) and its inverse are
    closed-form on each. A swing's few dozen samples are computed in plain floats: this runs in
    a control tick (the plan of one swing), where numpy's per-call costs would dominate.
    """
    return np.array(sample_rows_with_corner_ramps(np.asarray(points, dtype=float).tolist(), step, ramp,
                                                  min_fraction, corner_angle))


def plan_swing(
    shape: SwingShape,
    start,
    end,
    *,
    step: float,
    height: float,
    depth: float,
    circumradius: float,
    ramp: float = 0.0,
) -> SwingPath:
    """A swing sampled per tick (cruise step `step`, corner ramps of length `ramp`), with the
    descending (contact-check) mask and the sample index of the nominal foothold."""
    planning = plan_swing_steps(shape, start, end, step=step, height=height, depth=depth,
                                circumradius=circumradius, ramp=ramp)
    while True:
        try:
            next(planning)
        except StopIteration as done:
            return done.value


def plan_swing_steps(shape: SwingShape, start, end, *, step: float, height: float, depth: float,
                     circumradius: float, ramp: float = 0.0, pieces: int = 1):
    """Generator: `plan_swing` in `pieces` pieces of equally many samples, yielding after each
    but the last, so the control loop spreads a plan over `pieces` ticks; the SwingPath is its
    return value. Plain floats, one pass over the samples: a swing has a hundred or two, at
    which size the per-call cost of numpy's dozens of small operations is what a plan costs."""
    waypoints, td = swing_waypoints(
        shape, start, end, height=height, depth=depth, circumradius=circumradius
    )
    corners = waypoints.tolist()
    cum = _arclengths(corners)
    last = len(cum) - 1
    law = None if cum[-1] <= 0.0 else _arclength_law(corners, cum, step, ramp, 0.25, math.radians(20.0))
    n = 1 if law is None else law.ticks
    per_piece = -(-n // max(1, pieces))
    td_s = cum[td] - 1e-9
    flat = array("d")
    append = flat.append
    arclength = law.at if law is not None else None
    touchdown = None  # the first sample whose walked arc length (chords: corners cut) reaches td_s
    walked = 0.0
    px, py, pz = corners[0]
    top = -math.inf
    for k in range(1, n + 1):
        if k == n:  # the last sample is the path's end
            x, y, z = corners[last]
        else:  # _point_at, inline: this loop is most of a plan's cost
            s = arclength(float(k))
            j = bisect.bisect_right(cum, s) - 1
            if j < 0:
                x, y, z = corners[0]
            elif j >= last:
                x, y, z = corners[last]
            elif cum[j] == s:
                x, y, z = corners[j]
            else:
                (ax, ay, az), (bx, by, bz) = corners[j], corners[j + 1]
                ds, h = s - cum[j], cum[j + 1] - cum[j]
                x, y, z = (bx - ax) / h * ds + ax, (by - ay) / h * ds + ay, (bz - az) / h * ds + az
        dx, dy, dz = x - px, y - py, z - pz
        walked += math.sqrt(dx * dx + dy * dy + dz * dz)
        if touchdown is None and walked >= td_s:
            touchdown = k - 1
        if z > top:
            top = z
        append(x)
        append(y)
        append(z)
        px, py, pz = x, y, z
        if not k % per_piece and k < n:
            yield
    touchdown_index = n - 1 if touchdown is None else touchdown
    apex = n - 1  # the last sample within 1e-9 of the top: the contact check starts after it
    while flat[3 * apex + 2] < top - 1e-9:
        apex -= 1
    checks = (False,) * (apex + 1) + (True,) * (n - apex - 1)
    points = np.frombuffer(flat, dtype=float).reshape(n, 3).copy()
    return SwingPath(points, np.array(checks, dtype=bool), touchdown_index, flat, checks)
