"""Cartesian foot trajectories: swing shapes as polylines, resampled per control tick.

The seed thesis interpolates the foot in Cartesian space with a fixed step (0.4 mm for its
datasets) and converts each sample with IK; joint-space steps then vary slightly, which is what
the robot really executes. Shapes are built as waypoint polylines (curves as fine polylines) and
resampled at equal arc length, either by step length or by duration.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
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
    """Sampled swing: foot positions per tick and where the contact check is active."""

    points: np.ndarray  # (N, 3), first sample is one step after the start point
    descending: np.ndarray  # (N,) bool: past the apex and moving down -> check for contact
    touchdown_index: int  # sample where the nominal foothold (expected ground) is reached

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


def _corner_arclengths(points: np.ndarray, cum: np.ndarray, angle: float) -> list[float]:
    """Arc lengths of the path start and of interior waypoints turning by more than `angle`
    (plain floats: a swing has a handful of waypoints, and this runs in a control tick)."""
    corners = [0.0]
    prev = None
    rows = points.tolist()
    for i in range(len(rows) - 1):
        d = [b - a for a, b in zip(rows[i], rows[i + 1])]
        n = math.sqrt(sum(c * c for c in d))
        if n <= 1e-12:
            continue
        u = [c / n for c in d]
        if prev is not None and math.acos(max(-1.0, min(1.0, sum(a * b for a, b in zip(prev, u))))) > angle:
            corners.append(float(cum[i]))
        prev = u
    return corners


def _ramp_distance(tau: np.ndarray, v0: float, step: float, accel: float) -> np.ndarray:
    """Arc length travelled `tau` ticks after leaving a corner at speed v0, accelerating at
    `accel` up to the cruise `step` (the inverse of `_ramp_time`)."""
    tau_r = (step - v0) / accel
    tr = np.minimum(tau, tau_r)
    return tr * (v0 + 0.5 * accel * tr) + np.maximum(tau - tau_r, 0.0) * step


def _ramp_time(d: float, v0: float, step: float, ramp: float, accel: float) -> float:
    """Ticks to travel arc length d from a corner (see `_ramp_distance`)."""
    dr = min(d, ramp)
    return (math.sqrt(v0 * v0 + 2.0 * accel * dr) - v0) / accel + max(d - ramp, 0.0) / step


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
    closed-form on each: this runs in a control tick (the plan of one swing).
    """
    seg = np.sqrt(np.square(np.diff(points, axis=0)).sum(axis=1))
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(cum[-1])
    if total <= 0.0:
        return points[-1:].copy()
    if ramp > 0:
        corners = _corner_arclengths(points, cum, corner_angle)
        v0 = step * min_fraction
        accel = (step * step - v0 * v0) / (2.0 * ramp)
        # Piece p covers the ticks [start_p, start_p + length_p); in it, the arc length is
        # s = base_p + sign_p * D(tau), tau = tau0_p + rate_p * (t - start_p), D = _ramp_distance.
        start, base, sign, tau0, rate = [], [], [], [], []
        t = 0.0
        for j, c in enumerate(corners):
            before = c - (0.0 if j == 0 else (corners[j - 1] + c) / 2.0)
            after = (total if j + 1 == len(corners) else (c + corners[j + 1]) / 2.0) - c
            t_in = _ramp_time(before, v0, step, ramp, accel)
            start += [t, t + t_in]
            base += [c, c]
            sign += [-1.0, 1.0]
            tau0 += [t_in + t, -(t + t_in)]  # approaching: tau = t_in - (t - start); leaving: t - start
            rate += [-1.0, 1.0]
            t += t_in + _ramp_time(after, v0, step, ramp, accel)
        n = max(1, math.ceil(t - 1e-9))
        ticks = np.arange(1, n + 1, dtype=float)
        piece = np.searchsorted(np.array(start), ticks, side="right") - 1
        tau = np.array(tau0)[piece] + np.array(rate)[piece] * ticks
        s = np.array(base)[piece] + np.array(sign)[piece] * _ramp_distance(np.maximum(tau, 0.0), v0, step, accel)
    else:
        n = max(1, math.ceil(total / step - 1e-9))
        s = np.arange(1, n + 1, dtype=float) * step
    s = np.minimum(s, total)
    s[-1] = total
    return np.stack([np.interp(s, cum, points[:, k]) for k in range(points.shape[1])], axis=1)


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
    waypoints, td = swing_waypoints(
        shape, start, end, height=height, depth=depth, circumradius=circumradius
    )
    points = sample_with_corner_ramps(waypoints, step, ramp)
    seg = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
    td_s = float(seg[:td].sum())
    walked = np.cumsum(np.linalg.norm(np.diff(np.vstack([waypoints[:1], points]), axis=0), axis=1))
    touchdown_index = int(min(np.searchsorted(walked, td_s - 1e-9), len(points) - 1))
    z = points[:, 2]
    apex = int(np.flatnonzero(z >= z.max() - 1e-9)[-1])
    descending = np.zeros(len(points), dtype=bool)
    descending[apex + 1 :] = True
    return SwingPath(points, descending, touchdown_index)
