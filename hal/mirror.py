"""MirrorHAL: ideal servos, measured = the last goals (ros2_control's mock hardware).

No physics and no weight on the legs: the daemon runs, stands, walks and sits on it without
MuJoCo, which is what a robot install's `scarabd --hal mock` uses.
"""
from __future__ import annotations

import numpy as np

from hal.interface import HAL, JointSample

DT = 0.01


class MirrorHAL(HAL):
    kind = "mock"
    feels_load = False  # measured = goals: no weight on the legs, so no lifted-robot watch

    def __init__(self, initial: np.ndarray):
        self._q = np.array(initial, dtype=float)
        self._t = 0.0
        self.torque_on = False
        self.is_open = False

    def open(self) -> None:
        self.is_open = True

    def close(self) -> None:
        self.torque_on = False
        self.is_open = False

    def torque(self, enabled: bool) -> None:
        self.torque_on = enabled

    def read(self) -> JointSample:
        return JointSample(self._t, self._q.copy())

    def write(self, goals: np.ndarray) -> None:
        if self.torque_on:
            self._q[:] = goals

    def advance(self) -> None:
        self._t += DT
