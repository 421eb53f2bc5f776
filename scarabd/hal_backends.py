"""Which HAL backend the daemon runs on, built from its name (`--hal mock|emulator|dynamixel`).

The emulator world is imported only when `--hal emulator` is asked for, so a robot install
without the lab extra runs `--hal dynamixel` and `--hal mock`. By default the world runs in a
process of its own (hal.emulator.world_process), as real servos are hardware of their own, and
the daemon's process never imports MuJoCo; `[hal] emulator_process = false` keeps it in-process.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from hal.interface import HAL
from hal.mirror import DT, MirrorHAL


class HalError(RuntimeError):
    """The HAL cannot be opened; the message says why."""


def open_hal(kind: str, robot, sit_joints: np.ndarray, *, terrain: str = "flat", seed: int = 0,
             ports: dict | None = None, packet_timeout_ms: float | None = None,
             emulator_process: bool = True) -> HAL:
    """Build and open the HAL named by `kind`; HalError with one clear line when it cannot.

    emulator_process (emulator): the world steps in its own process (WorldProcessHAL); False:
    in this one, on the control thread (WorldRealtimeHAL, its `world` at hand for tests).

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
        from importlib.util import find_spec

        try:
            from hal.emulator.terrain import parse_terrain
            if find_spec("mujoco") is None:
                raise ImportError("No module named 'mujoco'")
        except ImportError as exc:
            raise HalError(f"the emulator world is not available ({exc}); use --hal mock") from None
        try:
            parse_terrain(terrain, seed)
        except ValueError as exc:
            raise HalError(f"hal.terrain: {exc}") from None
        if emulator_process:
            from hal.emulator.world_process import WorldProcessError, WorldProcessHAL

            hal = WorldProcessHAL(robot, sit_joints, terrain=terrain, seed=seed, dt=DT)
            try:
                hal.open()  # builds the world, seated, in the child
            except (WorldProcessError, OSError) as exc:
                raise HalError(f"the emulator world process: {exc}" if isinstance(exc, OSError) else str(exc)) from None
            return hal
        from hal.emulator.lockstep_hal import WorldLockstepHAL
        from hal.emulator.realtime_hal import WorldRealtimeHAL, seated_world

        hal = WorldRealtimeHAL(WorldLockstepHAL(seated_world(robot, sit_joints, terrain, seed), dt=DT))
    else:
        raise HalError(f"unknown HAL {kind!r}; choose mock, emulator or dynamixel")
    hal.open()
    return hal
