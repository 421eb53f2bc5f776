"""The MuJoCo world behind the wire-level AX-12 emulator: a `ServoBackend` per bus, and a thread
that steps the world in real time.

The chain (`AX12Chain`) owns the firmware as the host sees it: control table, status packets,
alarm shutdown. The world's `ServoModel` owns the physics: where each joint is, its motor,
its temperature. `WorldBackend` is the seam: the chain's sensor reads come from the servo
model's readouts, and its motion registers are written into the servo model's control-table
arrays. Chain position k of a bus is the joint `joints[k]` (canonical index leg * 3 + joint),
fixed for the life of the chain: a servo keeps its place on the robot when its ID changes.

Locking: one world, one lock. Every PtyBus serving the world and the physics thread must share
it (`RealTimeWorld.lock`), so a reply never sees the world half-stepped.
"""
from __future__ import annotations

import threading
import time
from typing import Callable, Sequence

from gait.robot import JOINT_NAMES, LEG_NAMES, Robot
from hal.ax12 import CW_BIT, SPEED_UNIT
from hal.emulator.bus import AX12Chain, ServoCommand, ServoState
from hal.emulator.world import World
from hal.protocol1 import ErrorBit

_OVERLOAD = int(ErrorBit.OVERLOAD)


def bus_joints(robot: Robot) -> dict[str, tuple[int, ...]]:
    """Bus name -> joint indices of the legs wired to it, in canonical order (buses with no leg
    are left out)."""
    out: dict[str, list[int]] = {b.name: [] for b in robot.buses}
    for leg in robot.legs:
        out[leg.bus].extend(leg.index * len(JOINT_NAMES) + j for j in range(len(JOINT_NAMES)))
    return {name: tuple(joints) for name, joints in out.items() if joints}


def joint_servo_ids(robot: Robot, joints: Sequence[int]) -> list[int]:
    n = len(JOINT_NAMES)
    return [robot.leg(LEG_NAMES[j // n]).joints[j % n].servo_id for j in joints]


def _directional(magnitude: float, negative: bool) -> int:
    """A 10-bit magnitude with the AX-12's direction bit 10 (set = clockwise)."""
    value = min(1023, int(abs(magnitude) + 0.5))
    return value | CW_BIT if negative and value else value


class WorldBackend:
    """`ServoBackend` over `world.servos` for one bus: chain index k <-> joint `joints[k]`.

    Sensors, as the AX-12 infers them: present position (the servo model's 10-bit reading),
    present speed (shaft speed, 0.111 rpm units, bit 10 = CW), present load (the drive output,
    not a torque measurement), voltage (0.1 V), temperature (C, the thermal model). The chain
    derives overheat and input voltage itself, from temperature and voltage against its own
    EEPROM limits. Overload is detected by the servo model (a second of saturated stall) and
    is a latch of the firmware: once `attach`ed to its chain, the backend sets the chain
    servo's latch, which the host's Torque Limit write clears as on the real servo.
    """

    def __init__(self, world: World, joints: Sequence[int]):
        self.world = world
        self.servos = world.servos
        self.joints = tuple(int(j) for j in joints)
        if not self.joints or any(not 0 <= j < self.servos.n for j in self.joints):
            raise ValueError(f"joint indices must be in 0..{self.servos.n - 1}, got {joints}")
        self._firmware: list | None = None

    def attach(self, chain: AX12Chain) -> "WorldBackend":
        """Hand overload detections to `chain`'s firmware latches (see the class doc)."""
        if len(chain.servos) != len(self.joints):
            raise ValueError(f"chain of {len(chain.servos)} servos for {len(self.joints)} joints")
        self._firmware = chain.servos
        return self

    def state(self, index: int) -> ServoState:
        s, j = self.servos, self.joints[index]
        speed = float(s.present_speed[j]) / SPEED_UNIT
        load = float(s.present_load[j]) * 1023.0
        overload = int(s.error[j]) & _OVERLOAD
        if overload and self._firmware is not None:
            # Latched in the firmware, not reported as a sensor bit: the chain judges its
            # shutdown after a write by the state sampled before it, so a sensor bit would
            # trip the very Torque Limit write meant to revive the servo.
            self._firmware[index].latched |= _OVERLOAD
            overload = 0
        return ServoState(
            position=int(s.present_position[j]),
            speed=_directional(speed, speed < 0),
            load=_directional(load, load < 0),
            voltage=int(float(s.voltage[j]) * 10.0 + 0.5),
            temperature=int(float(s.temperature[j]) + 0.5),
            moving=bool(s.moving[j]),
            errors=overload,
        )

    def command(self, index: int, command: ServoCommand) -> None:
        s, j = self.servos, self.joints[index]
        if command.torque_limit > 0 and s.torque_limit[j] == 0:
            # Torque Limit rewritten after a shutdown (or a power-up): the overload latch is
            # dropped; it comes back after another second of stall if the cause persists.
            s.error[j] &= ~_OVERLOAD
        s.torque_enable[j] = int(command.torque_enable)
        s.goal[j] = command.goal_position
        s.moving_speed[j] = command.moving_speed
        s.torque_limit[j] = command.torque_limit
        s.cw_margin[j] = command.cw_compliance_margin
        s.ccw_margin[j] = command.ccw_compliance_margin
        s.cw_slope[j] = command.cw_compliance_slope
        s.ccw_slope[j] = command.ccw_compliance_slope
        s.punch[j] = command.punch


class RealTimeWorld:
    """Steps `world` by the wall clock, `period` s per step, holding `lock` while it steps.

    When the machine cannot keep up for more than `max_lag` s, the lag is dropped and counted
    in `slipped_steps`: the world then runs slower than real time, never in catch-up bursts.
    """

    def __init__(self, world: World, period: float = 0.005, *, lock: threading.RLock | None = None,
                 max_lag: float = 0.1, clock: Callable[[], float] = time.monotonic):
        if period < world.timestep:
            raise ValueError(f"physics period {period} s is shorter than the world timestep {world.timestep} s")
        self.world = world
        self.period = period
        self.lock = lock if lock is not None else threading.RLock()
        self.max_lag = max_lag
        self.clock = clock
        self.steps = 0
        self.slipped_steps = 0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> "RealTimeWorld":
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="world physics", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self.error is not None:
            raise RuntimeError(f"world physics thread died: {self.error!r}") from self.error

    def _run(self) -> None:
        try:
            due = self.clock() + self.period
            while not self._stop.wait(max(0.0, due - self.clock())):
                with self.lock:
                    self.world.step(self.period)
                self.steps += 1
                due += self.period
                lag = self.clock() - due
                if lag > self.max_lag:
                    self.slipped_steps += int(lag / self.period)
                    due = self.clock() + self.period
        except BaseException as exc:  # a bug, never bad input: stop() raises it
            self.error = exc

    def __enter__(self) -> "RealTimeWorld":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
