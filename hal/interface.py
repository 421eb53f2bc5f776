"""The hardware abstraction the control loop talks to (ros2_control's read -> update -> write).

Backends: `MockHAL` (the physics world stepped in-process, in lockstep with the controller),
the Dynamixel driver (the real bus, or the wire-level emulator on a pty). Joint vectors are
(18,) in the canonical order leg-major (LF LM LR RF RM RR) x (coxa femur tibia), radians in the
DESIGN section 4 convention; ticks never leave `hal/`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

N_JOINTS = 18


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


class HAL(Protocol):
    def open(self) -> None: ...

    def close(self) -> None: ...

    def torque(self, enabled: bool) -> None: ...

    def read(self) -> JointSample: ...

    def write(self, goals: np.ndarray) -> None: ...
