"""The physics side of emulated AX-12A servos: what the firmware asks of it, and a simple one.

The emulated firmware (`hal.emulator.firmware`) reads sensor values from a `ServoBackend` and
tells it the motion registers; `FollowerBackend` is a first-order position follower for tests
and the stand-alone emulator (the MuJoCo world is `hal.emulator.world_backend`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, Sequence

__all__ = ["FollowerBackend", "ServoBackend", "ServoCommand", "ServoState"]


@dataclass(frozen=True)
class ServoState:
    """What the servo's sensors say, in control-table units."""

    position: int = 512  # ticks 0..1023
    speed: int = 0  # 0..2047, 0.111 rpm per unit, bit 10 = turning CW
    load: int = 0  # 0..2047, ~0.1 % of max output, bit 10 = CW
    voltage: int = 120  # 0.1 V
    temperature: int = 30  # degC
    moving: bool = False
    errors: int = 0  # ErrorBit mask the hardware raises itself (overheat, overload, voltage)


@dataclass(frozen=True)
class ServoCommand:
    """What the firmware asks the motor controller to do (the RAM registers that matter)."""

    torque_enable: bool
    goal_position: int
    moving_speed: int  # 0 = no speed control (max)
    torque_limit: int  # 0..1023; 0 after an alarm shutdown
    cw_compliance_margin: int
    ccw_compliance_margin: int
    cw_compliance_slope: int
    ccw_compliance_slope: int
    punch: int


class ServoBackend(Protocol):
    """The physical servos behind the emulated firmware.

    `state(i)` is called whenever the firmware needs a sensor value (every status reply, every
    READ of the present-value registers); `command(i, cmd)` whenever a motion register changes,
    at start-up, after a reset and after a brown-out. Both take the chain index, not the ID.
    Time is the backend's business (see FollowerBackend.advance).
    """

    def state(self, index: int) -> ServoState: ...

    def command(self, index: int, command: ServoCommand) -> None: ...


# AX-12 speed unit and the fastest the motor can go (59 rpm at 12 V, reference §2.2)
_TICKS_PER_S_PER_SPEED_UNIT = (0.111 * 360.0 / 60.0) / (300.0 / 1023.0)
_MAX_SPEED_UNITS = 531


class FollowerBackend:
    """A first-order position follower per servo, for tests and the stand-alone emulator.

    With torque on and a non-zero torque limit the position approaches the goal with time
    constant `tau`, no faster than Moving Speed (0 = the motor's 59 rpm). Nothing moves until
    `advance(dt)` is called. Voltage, temperature and hardware error bits are settable.
    """

    def __init__(self, n: int, position: int | Sequence[int] = 512, tau: float = 0.03,
                 voltage: int = 120, temperature: int = 30):
        positions = [position] * n if isinstance(position, int) else list(position)
        if len(positions) != n:
            raise ValueError(f"{len(positions)} initial positions for {n} servos")
        self.tau = tau
        self._pos = [float(p) for p in positions]
        self._speed = [0.0] * n  # ticks/s, signed
        self._cmd: list[ServoCommand | None] = [None] * n
        self._voltage = [voltage] * n
        self._temperature = [temperature] * n
        self._errors = [0] * n

    def state(self, index: int) -> ServoState:
        pos = min(1023, max(0, round(self._pos[index])))
        v = self._speed[index]
        speed = min(1023, round(abs(v) / _TICKS_PER_S_PER_SPEED_UNIT)) | (0x400 if v < 0 else 0)
        cmd = self._cmd[index]
        load, moving = 0, False
        if cmd is not None and cmd.torque_enable:
            err = cmd.goal_position - self._pos[index]
            margin = cmd.cw_compliance_margin if err < 0 else cmd.ccw_compliance_margin
            slope = max(1, cmd.cw_compliance_slope if err < 0 else cmd.ccw_compliance_slope)
            drive = 0.0 if abs(err) <= margin else min(1.0, (abs(err) - margin) / slope)
            load = min(1023, round(drive * cmd.torque_limit))
            load |= 0x400 if err < 0 and load else 0  # bit 10: pushing CW
            moving = abs(err) > margin or abs(v) > 1.0
        return ServoState(pos, speed, load, self._voltage[index], self._temperature[index], moving,
                          self._errors[index])

    def command(self, index: int, command: ServoCommand) -> None:
        self._cmd[index] = command

    def advance(self, dt: float) -> None:
        if dt <= 0:
            return
        alpha = 1.0 - math.exp(-dt / self.tau)
        for i, cmd in enumerate(self._cmd):
            if cmd is None or not cmd.torque_enable or cmd.torque_limit == 0:
                self._speed[i] = 0.0
                continue
            units = cmd.moving_speed & 0x3FF
            vmax = _TICKS_PER_S_PER_SPEED_UNIT * (min(units, _MAX_SPEED_UNITS) if units else _MAX_SPEED_UNITS)
            step = (cmd.goal_position - self._pos[i]) * alpha
            step = max(-vmax * dt, min(vmax * dt, step))
            self._pos[i] = min(1023.0, max(0.0, self._pos[i] + step))
            self._speed[i] = step / dt

    # test hooks
    def set_position(self, index: int, ticks: float) -> None:
        self._pos[index] = float(ticks)

    def set_voltage(self, index: int, decivolts: int) -> None:
        self._voltage[index] = decivolts

    def set_temperature(self, index: int, celsius: int) -> None:
        self._temperature[index] = celsius

    def set_errors(self, index: int, bits: int) -> None:
        self._errors[index] = bits

