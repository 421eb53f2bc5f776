"""WorldRealtimeHAL: the physics world as the real-time daemon drives it (`--hal emulator`).

`write()` only stores the goals and `advance()` steps the world 10 ms (about 1 ms of CPU,
timed as its own phase), so the loop's write phase measures what a write costs, not the
physics. `pose()` is the simulator's ground truth, labelled so (SCARAB has no IMU).
"""
from __future__ import annotations

import numpy as np

from hal.emulator.lockstep_hal import WorldLockstepHAL
from hal.interface import HAL, POSE_GROUND_TRUTH, HealthSource, JointSample, TrunkPose


class WorldRealtimeHAL(HAL):
    kind = "emulator"
    health_source = HealthSource.IN_TICK

    def __init__(self, lockstep: WorldLockstepHAL):
        self.lockstep = lockstep
        self.world = lockstep.world
        self._goals = np.zeros(18)
        self._written = False

    def open(self) -> None:
        self.lockstep.open()

    def close(self) -> None:
        self.lockstep.close()  # torque off

    def torque(self, enabled: bool) -> None:
        self.lockstep.torque(enabled)

    def read(self) -> JointSample:
        return self.lockstep.read()

    def write(self, goals: np.ndarray) -> None:
        self._goals[:] = goals
        self._written = True

    def advance(self) -> None:
        if self._written:
            self.lockstep.write(self._goals)
            self._written = False
        else:  # nothing written this tick: the servos keep their last goal (or are limp)
            self.world.step(self.lockstep.dt)

    def health(self):
        return self.lockstep.health()

    def health_into(self, temperature, load, shutdown) -> None:
        self.lockstep.health_into(temperature, load, shutdown)

    def limit_torque(self, joint: int, fraction: float) -> bool:
        return self.lockstep.limit_torque(joint, fraction)

    def kill(self, joint: int) -> None:
        """Drill: the servo of `joint` goes limp and never answers again."""
        self.lockstep.kill(joint)

    def revive(self, joint: int) -> bool:
        return self.lockstep.revive(joint)

    def pose(self) -> TrunkPose:
        w = self.world
        x, y, z = (float(v) for v in w.trunk_position())
        return TrunkPose(POSE_GROUND_TRUTH, x, y, z, float(w.trunk_yaw()), float(w.trunk_tilt()))
