"""The controller's vocabulary: robot states, gait modes and settings, velocity commands.

Kept apart from the controller so the daemon's config and the lab can name a mode or a state
without the controller's machinery; gait.controller re-exports every name.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from gait.patterns import GaitPattern
from gait.trajectory import SwingShape


class RobotState(str, Enum):
    SITTING = "sitting"
    STANDING_UP = "standing_up"
    STANDING = "standing"
    WALKING = "walking"
    SITTING_DOWN = "sitting_down"
    HOLDING = "holding"  # gait stopped where it was (the robot was lifted); see Controller.hold()


class GaitMode(str, Enum):
    ADAPTIVE = "adaptive"
    REGULAR = "regular"


class FramePhase(str, Enum):
    SWING = "swing"
    BODY = "body"


class CommandRejected(ValueError):
    """A command that is not allowed in the current state; the message says why."""


@dataclass(frozen=True)
class Velocity:
    vx: float = 0.0  # m/s, body frame
    vy: float = 0.0
    yaw_rate: float = 0.0  # rad/s

    def is_zero(self) -> bool:
        return self.vx == 0.0 and self.vy == 0.0 and self.yaw_rate == 0.0


@dataclass
class GaitSettings:
    """What the next frames walk; changed while walking, it applies at a frame boundary."""

    gait: GaitPattern
    mode: GaitMode
    shape: SwingShape
