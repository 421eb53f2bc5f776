"""The one hardware contract the control loop talks to (ros2_control's read -> update -> write).

Every method the daemon's loop and supervisor call is named here, with the default a backend
gets when it cannot do that thing; the loop never probes a backend for optional methods.
Joint vectors are (18,) in the canonical order leg-major (LF LM LR RF RM RR) x (coxa femur
tibia), radians in the DESIGN section 4 convention; ticks never leave `hal/`.

Backends: `hal.dynamixel_hal.DynamixelHAL` (the real bus, or the wire-level emulator on a pty),
`hal.mirror.MirrorHAL` (ideal servos, no physics), and in the lab half
`hal.emulator.lockstep_hal.WorldLockstepHAL` (the physics world stepped with each write),
`hal.emulator.realtime_hal.WorldRealtimeHAL` (the world stepped by `advance()` on the control
thread) and `hal.emulator.world_process.WorldProcessHAL` (that world in a process of its own,
stepping while the loop sleeps: the daemon's `--hal emulator` by default).
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Collection, NamedTuple

import numpy as np

N_JOINTS = 18
POSE_GROUND_TRUTH = "simulator_ground_truth"  # a simulated world's trunk pose (no IMU on SCARAB)


@dataclass(frozen=True)
class JointSample:
    """One read of all joints. `age` counts ticks since each joint was last read successfully
    (0 = fresh this tick); `ok` is False for a joint whose value is stale or lost. `misses`
    counts each joint's failed reads in a row (0 once it answers): a bus that reads a joint
    only every few ticks leaves it not-ok between reads after one dropped reply, so ticks of
    not-ok are no measure of a dead servo and reads are. None: the HAL does not say (every
    joint is read every tick, and a not-ok tick is a failed read)."""

    t: float  # s, the HAL's clock (simulation time or monotonic time)
    position: np.ndarray  # (18,) rad
    age: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS, dtype=np.int32))
    ok: np.ndarray = field(default_factory=lambda: np.ones(N_JOINTS, dtype=bool))
    misses: np.ndarray | None = None


@dataclass(frozen=True)
class ServoHealth:
    """What the HAL last heard from one servo (telemetry, the temperature and load watch)."""

    joint: str  # "LF.coxa"
    bus: str
    id: int
    voltage: float | None  # V
    temperature: int | None  # C
    load: float | None  # signed fraction of the maximum drive output (+ = counter-clockwise)
    error: int  # error byte of the latest status
    errors: tuple[str, ...]
    shutdown: bool  # alarm shutdown in effect (Torque Limit 0), awaiting recovery
    lost: bool
    age: int | None  # ticks since the last health read
    recoveries: int  # automatic shutdown recoveries so far


class TrunkPose(NamedTuple):
    """A trunk pose a backend knows itself (a simulator's ground truth), labelled as such."""

    source: str  # POSE_GROUND_TRUTH
    x: float  # m, world frame
    y: float
    z: float
    yaw: float  # rad
    tilt: float  # rad from upright


class HealthSource(enum.Enum):
    """How the loop learns servo temperature, load and shutdown from a backend."""

    NONE = "none"  # it cannot (ideal servos): no temperature or load watch
    IN_TICK = "in_tick"  # `health_into` is cheap enough for the control thread
    POLLED = "polled"  # `health()` costs bus time: a thread polls it off the tick


class HAL:
    """Base of every backend. The five abstract methods are the bus itself; the rest have
    the defaults of a backend that cannot do that thing, and a backend overrides what it can."""

    kind = "?"  # the --hal name: mock, emulator, dynamixel, world
    feels_load = True  # the legs carry the trunk's weight, so a lifted robot can be told apart
    held_at_open = False  # open() found the servos holding torque (a robot left standing)
    health_source = HealthSource.NONE

    def open(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        """Torque off and release the bus."""
        raise NotImplementedError

    def torque(self, enabled: bool) -> None:
        raise NotImplementedError

    def read(self) -> JointSample:
        raise NotImplementedError

    def write(self, goals: np.ndarray) -> None:
        """(18,) goal positions, rad."""
        raise NotImplementedError

    def advance(self) -> None:
        """The passing of one tick: a simulated world steps here, real servos need nothing."""

    def set_swinging(self, legs: Collection[int]) -> None:
        """The legs (indices into LEG_NAMES) swinging this tick, read first by a bus that
        cannot read every joint every tick. Default: every joint is read every tick."""

    def pose(self) -> TrunkPose | None:
        """The trunk pose the backend knows, or None (the robot has no IMU: odometry then)."""
        return None

    def health(self) -> tuple[ServoHealth, ...]:
        """Per servo in canonical order, or () when the backend has no health reads."""
        return ()

    def health_into(self, temperature: np.ndarray, load: np.ndarray, shutdown: np.ndarray) -> None:
        """Fill (18,) arrays in place (C, signed load fraction, alarm shutdown; NaN where not
        known). Only called when `health_source` is IN_TICK."""
        raise NotImplementedError(f"{type(self).__name__} has no in-tick health")

    def limit_torque(self, joint: int, fraction: float) -> bool:
        """Torque Limit of one servo := fraction of the robot description's. Returns whether
        it was applied (False: this backend cannot, or the servo does not answer)."""
        return False

    def bus_thread_ids(self) -> dict[str, int | None]:
        """Native ids of the threads doing serial I/O for the tick (they share its priority)."""
        return {}
