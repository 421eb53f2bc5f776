"""HAL backends as the real-time daemon drives them.

    emulator  the MuJoCo world, stepped 10 ms per tick from the control thread (real time)
    mock      ideal servos: measured = the last goals (ros2_control's mock hardware); no physics

Both add `advance()`, the part of the tick that stands for the passing of time: it steps the
physics world (≈1 ms of CPU, timed as its own phase) or nothing. `write()` only stores the goals,
so the loop's write phase measures what a write costs, not the physics.
`pose()` returns the trunk pose the HAL knows, or None: the emulator reports the simulator's
ground truth (SCARAB has no IMU; the label says so), the mock knows nothing.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from hal.interface import JointSample
from scarabd.telemetry import POSE_GROUND_TRUTH

DT = 0.01


class HalError(RuntimeError):
    """The HAL cannot be opened; the message says why."""


class MirrorHAL:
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

    def pose(self):
        return None


class RealtimeWorldHAL:
    """Wraps `hal.mock.MockHAL` (whose write() sets the goals *and* steps the world)."""

    kind = "emulator"

    def __init__(self, mock):
        self.mock = mock
        self.world = mock.world
        self._goals = np.zeros(18)
        self._written = False

    def open(self) -> None:
        self.mock.open()

    def close(self) -> None:
        self.mock.close()  # torque off

    def torque(self, enabled: bool) -> None:
        self.mock.torque(enabled)

    def read(self) -> JointSample:
        return self.mock.read()

    def write(self, goals: np.ndarray) -> None:
        self._goals[:] = goals
        self._written = True

    def advance(self) -> None:
        if self._written:
            self.mock.write(self._goals)
            self._written = False
        else:  # nothing written this tick: the servos keep their last goal (or are limp)
            self.world.step(self.mock.dt)

    def health(self):
        return self.mock.health()

    def health_into(self, temperature, load, shutdown) -> None:
        self.mock.health_into(temperature, load, shutdown)

    def limit_torque(self, joint: int, fraction: float) -> bool:
        return self.mock.limit_torque(joint, fraction)

    def pose(self):
        w = self.world
        x, y, z = (float(v) for v in w.trunk_position())
        return (POSE_GROUND_TRUTH, x, y, z, float(w.trunk_yaw()), float(w.trunk_tilt()))


def open_hal(kind: str, robot, sit_joints: np.ndarray, *, terrain: str = "flat", seed: int = 0,
             ports: dict | None = None, packet_timeout_ms: float | None = None):
    """Build and open the HAL named by `kind`; HalError with one clear line when it cannot.

    packet_timeout_ms (dynamixel): how long a read waits for its reply. The default (3 ms at a
    1 ms latency timer) makes a missing servo cheap. A longer one tolerates a slow adapter, hub
    or host (a late reply is then a reply, not a timeout), at the price of overrun ticks
    whenever a reply is really missing, and a lost servo re-probed only when the wait fits
    the tick's bus budget."""
    if kind == "dynamixel":
        from hal.bus_schedule import FTDI, PTY
        from hal.dynamixel_hal import DynamixelHAL, DynamixelHALError

        ports = dict(ports or {b.name: b.port for b in robot.buses})
        unknown = set(ports) - {b.name for b in robot.buses}
        if unknown:
            raise HalError(f"--port: unknown bus {sorted(unknown)}; the robot has {[b.name for b in robot.buses]}")
        # A pseudo-terminal (the wire-level emulator) answers faster than an FTDI adapter.
        timing = PTY if all(p.startswith("/dev/pts/") for p in ports.values()) else FTDI
        if packet_timeout_ms is not None:
            timing = dataclasses.replace(timing, timeout_s=packet_timeout_ms / 1e3)
        try:
            hal = DynamixelHAL(robot, ports, timing=timing, packet_timeout_ms=packet_timeout_ms)
            hal.open()
        except (DynamixelHALError, ValueError, OSError) as exc:
            raise HalError(str(exc)) from None
        return hal
    if kind == "mock":
        hal = MirrorHAL(sit_joints)
    elif kind == "emulator":
        try:
            from hal.emulator.terrain import parse_terrain
            from hal.emulator.world import World
            from hal.mock import MockHAL
        except ImportError as exc:
            raise HalError(f"the emulator world is not available ({exc}); use --hal mock") from None
        try:
            ground = parse_terrain(terrain, seed)
        except ValueError as exc:
            raise HalError(f"hal.terrain: {exc}") from None
        world = World(robot, terrain=ground)
        # Powered up seated: the trunk rests on the ground, the feet just touch it.
        world.reset(sit_joints, body_height=robot.gait.sit_height + robot.foot_radius + 0.002)
        hal = RealtimeWorldHAL(MockHAL(world, dt=DT))
    else:
        raise HalError(f"unknown HAL {kind!r}; choose mock, emulator or dynamixel")
    hal.open()
    return hal
