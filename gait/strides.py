"""Where the swinging feet go and how fast the gait may walk.

A foot lands half a cycle's travel ahead of its neutral stance position, so it spends the cycle
moving from +stride/2 to -stride/2 under the body. The command is scaled down so that no foot
travels more than `max_stride` per cycle; a frame lasts one nominal swing (flat ground) plus the
body phase.
"""
from __future__ import annotations

import math

import numpy as np

from gait.modes import GaitSettings, Velocity
from gait.robot import GaitDefaults
from gait.trajectory import SwingPath, SwingShape, plan_swing, plan_swing_steps

DT = 0.01  # s, the control tick


class StridePlanner:
    """Swing paths, stride targets and velocity limits for a robot's gait defaults `g` and its
    neutral stance feet (6, 3) in the body frame."""

    def __init__(self, g: GaitDefaults, neutral: np.ndarray):
        self.g = g
        self.neutral = neutral
        self._neutral_rows = np.asarray(neutral, dtype=float).tolist()
        self._nominal_ticks: dict[SwingShape, int] = {}

    def plan(self, shape: SwingShape, start: np.ndarray, target: np.ndarray, adaptive: bool) -> SwingPath:
        """The swing from `start` to `target`; adaptive swings search `search_depth` below it."""
        g = self.g
        return plan_swing(
            shape, start, target, step=g.swing_step, height=g.swing_height,
            depth=g.search_depth if adaptive else 0.0, circumradius=g.triangle_circumradius,
            ramp=g.swing_ramp,
        )

    def plan_steps(self, shape: SwingShape, start: np.ndarray, target: np.ndarray, adaptive: bool, pieces: int):
        """Generator: `plan` in `pieces` pieces (`plan_swing_steps`); the SwingPath is its
        return value."""
        g = self.g
        return plan_swing_steps(
            shape, start, target, step=g.swing_step, height=g.swing_height,
            depth=g.search_depth if adaptive else 0.0, circumradius=g.triangle_circumradius,
            ramp=g.swing_ramp, pieces=pieces,
        )

    def target(self, leg: int, strides) -> np.ndarray:
        """The foothold of `leg`'s swing: neutral plus half its cycle travel `strides[leg]`
        ((6, 2) as `cycle_strides` gives, or its rows)."""
        x, y, z = self._neutral_rows[leg]
        sx, sy = strides[leg]
        return np.array((x + sx / 2.0, y + sy / 2.0, z))

    def frame_duration(self, shape: SwingShape) -> float:
        """Nominal duration of one gait frame on flat ground, s."""
        if shape not in self._nominal_ticks:
            self._nominal_ticks[shape] = self._plan_nominal_swing(shape)
        return (self._nominal_ticks[shape] + round(self.g.body_duration / DT)) * DT

    def _plan_nominal_swing(self, shape: SwingShape) -> int:
        neutral = self.neutral[0]
        stride = self.g.max_stride
        end = neutral + np.array([stride / 2, 0.0, 0.0])
        start = neutral - np.array([stride / 2, 0.0, 0.0])
        return len(self.plan(shape, start, end, adaptive=False))

    def cycle_strides(self, v: Velocity, settings: GaitSettings) -> np.ndarray:
        """(6, 2) foot travel per gait cycle in the body frame at velocity v."""
        return np.array(self.cycle_stride_rows(v, settings))

    def cycle_stride_rows(self, v: Velocity, settings: GaitSettings) -> list[tuple[float, float]]:
        """`cycle_strides` as rows of 2 floats (the control tick's form)."""
        n = len(settings.gait.frames)
        tf = self.frame_duration(settings.shape)
        w = v.yaw_rate
        # Velocity of a ground point under each foot relative to the body: v + w x p.
        return [((v.vx - w * y) * tf * n, (v.vy + w * x) * tf * n) for x, y, _ in self._neutral_rows]

    def clamp_velocity(self, v: Velocity, settings: GaitSettings) -> Velocity:
        """Scale the command so that no foot travels more than max_stride per cycle."""
        for name, value in (("vx", v.vx), ("vy", v.vy), ("yaw_rate", v.yaw_rate)):
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value}")
        longest = float(np.linalg.norm(self.cycle_strides(v, settings), axis=1).max())
        if longest <= self.g.max_stride:
            return v
        k = self.g.max_stride / longest
        return Velocity(v.vx * k, v.vy * k, v.yaw_rate * k)
