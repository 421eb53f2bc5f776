"""Swings in the air: the gait's own swing trajectories executed by one leg with the robot on its
block (seed Fig. 10b), as calibration data for a contact estimator.

Each swing is planned exactly as the walking controller plans it (shape, step, corner ramps,
search below the expected ground) from a stance position to a foothold a random stride away,
and runs through to its final position because there is no ground to stop it. Between swings
the foot returns slowly to the next start (as the body phases carry a stance foot back) and
rests; those return moves are not part of the calibration record, so each swing is its own
segment of the log, starting from rest like a swing in a walk.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gait.kinematics import robot_kinematics
from gait.robot import LEG_NAMES, Robot
from gait.trajectory import SwingShape, interpolate_by_step, plan_swing

RETURN_STEP = 0.001  # m per tick for the unrecorded return move
REST_TICKS = (10, 40)


@dataclass(frozen=True)
class AirSwing:
    path: np.ndarray  # (N, 3) leg frame, one row per tick
    descending: np.ndarray  # (N,) bool


def plan_air_swings(robot: Robot, leg: str, n_swings: int, seed: int = 0,
                    shapes=tuple(SwingShape)) -> list[tuple[np.ndarray, AirSwing]]:
    """[(return move before the swing, the swing)], leg-frame foot positions per tick."""
    if leg not in LEG_NAMES:
        raise ValueError(f"unknown leg {leg!r}; legs are {', '.join(LEG_NAMES)}")
    kin = robot_kinematics(robot)[LEG_NAMES.index(leg)]
    g = robot.gait
    rng = np.random.default_rng(seed)
    neutral = kin.leg_to_body((g.stand_reach, 0.0, -g.stand_height))
    pos = neutral.copy()
    out = []
    for _ in range(n_swings):
        # any travel the gait can command: up to max_stride in any direction
        angle = rng.uniform(-np.pi, np.pi)
        stride = g.max_stride * np.sqrt(rng.uniform()) * np.array([np.cos(angle), np.sin(angle)])
        start = neutral.copy()
        start[:2] -= stride / 2.0
        end = neutral.copy()
        end[:2] += stride / 2.0
        shape = SwingShape(shapes[rng.integers(len(shapes))])
        swing = plan_swing(shape, start, end, step=g.swing_step, height=g.swing_height,
                           depth=g.search_depth, circumradius=g.triangle_circumradius,
                           ramp=g.swing_ramp)
        back = interpolate_by_step(np.stack([pos, start]), RETURN_STEP)
        rest = np.repeat(start[None], rng.integers(*REST_TICKS), axis=0)
        move = np.concatenate([back, rest])
        out.append((np.array([kin.body_to_leg(p) for p in move]),
                    AirSwing(np.array([kin.body_to_leg(p) for p in swing.points]), swing.descending)))
        pos = swing.points[-1]
    return out
