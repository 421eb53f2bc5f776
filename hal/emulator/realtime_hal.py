"""WorldRealtimeHAL: the physics world as the real-time daemon drives it (`--hal emulator`).

`write()` only stores the goals and `advance()` steps the world 10 ms (about 1 ms of CPU,
timed as its own phase), so the loop's write phase measures what a write costs, not the
physics. `pose()` is the simulator's ground truth, labelled so (SCARAB has no IMU).

The drills (scarabd.faults_safety) act through `lift`, `flip` and `set_temperature`, the same
methods the world-process HAL (hal.emulator.world_process) has, so no caller reaches into the
world. `seated_world` is the world both build for the daemon.
"""
from __future__ import annotations

import numpy as np

from hal.emulator.lockstep_hal import WorldLockstepHAL
from hal.interface import HAL, POSE_GROUND_TRUTH, HealthSource, JointSample, TrunkPose


def seated_world(robot, sit_joints: np.ndarray, terrain: str = "flat", seed: int = 0):
    """The daemon's world: `terrain` (hal.emulator.terrain names; ValueError if unknown), the
    robot powered up seated, its trunk resting on the ground and the feet just touching it."""
    from hal.emulator.terrain import parse_terrain
    from hal.emulator.world import World

    world = World(robot, terrain=parse_terrain(terrain, seed))
    world.reset(sit_joints, body_height=robot.gait.sit_height + robot.foot_radius + 0.002)
    return world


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

    def lift(self, height: float) -> float:
        """Drill: a hand lifts the trunk `height` m and holds it (0: sets it down); -> the
        weight it carries, N (World.lift)."""
        return self.world.lift(height)

    def flip(self) -> bool:
        """Drill: turn the robot over where it is (World.flip); -> whether it is now upside down."""
        self.world.flip()
        return bool(self.world.trunk_rotation()[2, 2] < 0.0)

    def set_temperature(self, joint: int, celsius: float) -> None:
        """Drill: the servo of `joint` is this hot now (it then cools with the thermal model)."""
        self.world.servos.temperature[joint] = celsius

    def pose(self) -> TrunkPose:
        w = self.world
        x, y, z = (float(v) for v in w.trunk_position())
        return TrunkPose(POSE_GROUND_TRUTH, x, y, z, float(w.trunk_yaw()), float(w.trunk_tilt()))
