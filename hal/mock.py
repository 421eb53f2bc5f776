"""MockHAL: the physics world stepped in-process, one control tick per write.

read() returns what the servos report now; write() sends the goals and advances the world by
one tick, so the controller and the world run in lockstep, as fast as the CPU allows.
"""
from __future__ import annotations

import numpy as np

from hal.emulator.world import World
from hal.interface import JointSample


class MockHAL:
    def __init__(self, world: World, dt: float = 0.01):
        self.world = world
        self.dt = dt
        self.is_open = False

    def open(self) -> None:
        self.is_open = True

    def close(self) -> None:
        self.world.set_torque(False)
        self.is_open = False

    def torque(self, enabled: bool) -> None:
        self.world.set_torque(enabled)

    def read(self) -> JointSample:
        return JointSample(self.world.time, self.world.measured())

    def write(self, goals: np.ndarray) -> None:
        self.world.set_goals(goals)
        self.world.step(self.dt)
