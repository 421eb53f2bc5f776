"""The emulated SCARAB on its servo buses: the MuJoCo world in real time, behind one AX-12 chain
per bus, each on its own pseudo-terminal, so a host talking to the ptys through the unmodified
dynamixel-sdk sees a robot that moves like the real one.

    with EmulatedRobot(world="block", faults="drop=0.01") as emu:
        emu.paths            # {"left": "/dev/pts/5", "right": "/dev/pts/6"}
        with emu.lock:       # the one lock of the world, its chains and the physics thread
            emu.world.true_positions()

`serve()` is `scarab emulate`: it prints `BUS PATH` lines and serves until SIGINT/SIGTERM.
The robot powers up seated (trunk on the ground; on the block: legs hanging), torque off,
as the servos do; the servos' EEPROM is commissioned (Return Delay 0, angle limits from the
joint limits).
"""
from __future__ import annotations

import dataclasses
import signal
import sys
import threading
from typing import Iterable, Mapping, TextIO

from gait.robot import Robot, load_robot
from hal.ax12 import JointMap
from hal.dynamixel_hal import angle_limit_ticks
from hal.emulator.bus import AX12Chain
from hal.emulator.faults import FaultEvent, FaultSpec, FaultSpecError, parse_faults
from hal.emulator.pty_bus import PtyBus
from hal.emulator.terrain import Flat, parse_terrain
from hal.emulator.world import BLOCK_HEIGHT, World, standing_pose
from hal.emulator.world_backend import RealTimeWorld, WorldBackend, bus_joints, joint_servo_ids

WORLD_NAMES = ("flat", "rough", "steps", "block")
DEFAULT_PHYSICS_PERIOD = 0.005  # s of world per step: the lock is held ~0.3 ms at a time


def make_world(robot: Robot, name: str = "flat", seed: int = 0) -> World:
    """The world named on the command line, the robot seated in it (its power-up pose)."""
    if name not in WORLD_NAMES:
        raise ValueError(f"unknown world {name!r}; choose one of {', '.join(WORLD_NAMES)}")
    block = name == "block"
    world = World(robot, terrain=Flat() if block else parse_terrain(name, seed), block=block)
    g = robot.gait
    sit = standing_pose(robot, g.sit_reach, g.sit_height)
    world.reset(sit, BLOCK_HEIGHT if block else g.sit_height + robot.foot_radius + 0.002)
    return world


def split_faults(spec: FaultSpec, ids_by_bus: Mapping[str, Iterable[int]]) -> dict[str, FaultSpec]:
    """One spec per bus: reply faults on every bus (each with its own RNG stream), servo events
    on the bus holding that ID, a brown-out on every bus (one power supply)."""
    ids_by_bus = {bus: set(ids) for bus, ids in ids_by_bus.items()}
    served = set().union(*ids_by_bus.values())
    unknown = sorted(spec.servo_ids - served)
    if unknown:
        raise FaultSpecError(f"fault spec names servo ID(s) {unknown} not on the served bus(es) "
                             f"{', '.join(ids_by_bus)}")
    out = {}
    for k, (bus, ids) in enumerate(ids_by_bus.items()):
        events: tuple[FaultEvent, ...] = tuple(e for e in spec.events if e.servo_id is None or e.servo_id in ids)
        out[bus] = dataclasses.replace(spec, events=events, seed=spec.seed + k)
    return out


class EmulatedRobot:
    """The world, one chain + pty per bus and the physics thread; see the module doc.

    buses:  bus names to serve (default: every bus with legs); the others' servos are absent
    faults: a fault spec (hal.emulator.faults), split over the buses by servo ID
    """

    def __init__(self, robot: Robot | None = None, *, world: str | World = "flat", seed: int = 0,
                 faults: str | FaultSpec | None = None, buses: Iterable[str] | None = None,
                 physics_period: float = DEFAULT_PHYSICS_PERIOD, wire_timing: bool = True,
                 eeprom: Mapping[str, int] | None = None):
        self.robot = robot if robot is not None else load_robot()
        layout = bus_joints(self.robot)
        names = list(layout) if buses is None else list(dict.fromkeys(buses))
        for name in names:
            if name not in layout:
                raise ValueError(f"unknown bus {name!r}; the robot's buses are {', '.join(layout)}")
        self.joints = {name: layout[name] for name in names}
        self.ids = {name: joint_servo_ids(self.robot, joints) for name, joints in self.joints.items()}
        spec = parse_faults(faults) if isinstance(faults, str) else (faults or FaultSpec())
        specs = split_faults(spec, self.ids)  # bad input fails before the world is built
        self.world = world if isinstance(world, World) else make_world(self.robot, world, seed)
        self.physics = RealTimeWorld(self.world, physics_period)
        self.lock = self.physics.lock
        limits = angle_limit_ticks(JointMap.from_robot(self.robot))  # what the HAL's self-check expects
        self.chains: dict[str, AX12Chain] = {}
        for name, joints in self.joints.items():
            backend = WorldBackend(self.world, joints)
            chain = AX12Chain(self.ids[name], backend, specs[name], eeprom=eeprom, wire_timing=wire_timing)
            backend.attach(chain)
            for servo, (cw, ccw) in zip(chain.servos, (limits[j] for j in joints)):
                servo.set("cw_angle_limit", cw)
                servo.set("ccw_angle_limit", ccw)
            self.chains[name] = chain
        self.servers: dict[str, PtyBus] = {}
        self._started = False

    @property
    def paths(self) -> dict[str, str]:
        return {name: server.path for name, server in self.servers.items()}

    def start(self) -> "EmulatedRobot":
        if self._started:
            return self
        self._started = True
        try:
            for name, chain in self.chains.items():
                server = PtyBus(chain)
                server.lock = self.lock  # one world: its chains and its physics share one lock
                self.servers[name] = server
            for server in self.servers.values():
                server.start()  # fault @times count from here, within a millisecond per bus
            self.physics.start()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        errors = []
        for server in self.servers.values():
            try:
                server.stop()
            except RuntimeError as exc:
                errors.append(exc)
        try:
            self.physics.stop()
        except RuntimeError as exc:
            errors.append(exc)
        if errors:
            raise errors[0]

    def failure(self) -> BaseException | None:
        """The exception a serving thread died of, if any."""
        for server in self.servers.values():
            if server.error is not None:
                return server.error
        return self.physics.error

    def __enter__(self) -> "EmulatedRobot":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def serve(emulated: EmulatedRobot, *, out: TextIO = sys.stdout, poll_s: float = 0.2) -> int:
    """Serve until SIGINT/SIGTERM, printing `BUS PATH` per bus first; 0, or 1 if a thread died."""
    done = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: done.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with emulated:
            for name, path in emulated.paths.items():
                print(f"{name} {path}", file=out, flush=True)
            while not done.wait(poll_s):
                if emulated.failure() is not None:
                    break
        return 0
    except RuntimeError as exc:  # a serving thread died of a bug: say so, do not hang
        print(f"emulate: {exc}", file=sys.stderr)
        return 1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
