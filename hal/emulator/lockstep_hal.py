"""WorldLockstepHAL: the physics world stepped in-process, one control tick per write.

read() returns what the servos report now; write() sends the goals and advances the world by
one tick, so the controller and the world run in lockstep, as fast as the CPU allows.
health() reports what a health read of the real servos would (temperature, load, alarm bits)
from the servo model; limit_torque() and kill() are the safety layers' levers and faults.
`Answers` is how a dead servo reads (stale, ageing); the world-process HAL uses it too.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from hal.interface import HAL, HealthSource, JointSample, ServoHealth

if TYPE_CHECKING:  # the world process's HAL uses Answers without loading MuJoCo
    from hal.emulator.world import World


class Answers:
    """Which servos answer a read. A dead servo's value stays at its last reading and its age
    (= its failed reads in a row: every read reads all) grows by one per read."""

    def __init__(self, n: int):
        self.dead = np.zeros(n, dtype=bool)  # servos that stopped answering
        self._last = None  # positions of the last read (a dead servo's value stays stale)
        self._age = np.zeros(n, dtype=np.int32)

    def sample(self, t: float, q: np.ndarray) -> JointSample:
        """The read of fresh positions `q` (an array it keeps) at time t."""
        if not self.dead.any():
            self._last = q
            return JointSample(t, q)
        q[self.dead] = self._last[self.dead]
        self._last = q
        self._age[self.dead] += 1
        age = self._age.copy()
        return JointSample(t, q, age, ~self.dead, age)

    def kill(self, joint: int, q_now: np.ndarray) -> None:
        """`joint` stops answering; q_now: the positions now (its stale value before any read)."""
        if self._last is None:
            self._last = q_now
        self.dead[joint] = True

    def revive(self, joint: int) -> bool:
        """`joint` answers again from the next read; False if it was not dead."""
        if not self.dead[joint]:
            return False
        self.dead[joint] = False
        self._age[joint] = 0
        return True


class WorldLockstepHAL(HAL):
    kind = "world"
    health_source = HealthSource.IN_TICK

    def __init__(self, world: World, dt: float = 0.01):
        self.world = world
        self.dt = dt
        self.is_open = False
        self.answers = Answers(len(world.servos.goal))
        self.dead = self.answers.dead  # the same array: servos that stopped answering

    def open(self) -> None:
        self.is_open = True

    def close(self) -> None:
        self.world.set_torque(False)
        self.is_open = False

    def torque(self, enabled: bool) -> None:
        self.world.set_torque(enabled)
        if self.dead.any():
            self.world.servos.torque_enable[self.dead] = 0

    def read(self) -> JointSample:
        return self.answers.sample(self.world.time, self.world.measured())

    def kill(self, joint: int) -> None:
        """The servo of `joint` dies: it goes limp and never answers again."""
        self.answers.kill(joint, self.world.measured())
        self.world.servos.torque_enable[joint] = 0

    def revive(self, joint: int) -> bool:
        """A drill's end: the dead servo answers again from the next read, limp until the next
        torque-on (as a servo whose power came back). False if it was not dead."""
        return self.answers.revive(joint)

    def limit_torque(self, joint: int, fraction: float) -> bool:
        """Torque Limit of one servo := fraction of the robot description's; False if it is dead."""
        if self.dead[joint]:
            return False
        s = self.world.servos
        s.torque_limit[joint] = int(round(s.servo.torque_limit * fraction))
        return True

    def health_into(self, temperature: np.ndarray, load: np.ndarray, shutdown: np.ndarray) -> None:
        """The temperature watch's view, cheap enough for the control tick: (18,) arrays filled
        in place (C, signed fraction of the maximum output, alarm shutdown); NaN for a dead servo."""
        s = self.world.servos
        np.copyto(temperature, s.temperature)
        np.copyto(load, s.present_load)
        np.not_equal(s.error & s.alarm_shutdown, 0, out=shutdown)
        if self.dead.any():
            temperature[self.dead] = np.nan
            load[self.dead] = np.nan
            shutdown[self.dead] = False

    def health(self):
        """Per servo, canonical order, from the servo model."""
        from gait.robot import joint_name
        from hal.protocol1 import decode_error

        s = self.world.servos
        out = []
        for j in range(len(self.dead)):
            name = joint_name(j)
            err = int(s.error[j])
            dead = bool(self.dead[j])
            out.append(ServoHealth(name, "world", j + 1, None if dead else float(s.voltage[j]),
                                   None if dead else int(round(s.temperature[j])),
                                   None if dead else float(s.present_load[j]), err, decode_error(err),
                                   bool(err & int(s.alarm_shutdown[j])), dead, 0, 0))
        return tuple(out)

    def write(self, goals: np.ndarray) -> None:
        self.world.set_goals(goals)
        self.world.step(self.dt)
