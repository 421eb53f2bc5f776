"""The HAL over the real servo buses: one `DynamixelBus` per bus, each served by its own thread.

Per tick each bus thread performs the reads `hal.bus_schedule.BusSchedule` plans and the HAL
assembles the 18 joints: `age` = ticks since that joint's last good read, `ok` = False for a
joint whose servo is lost, did not answer its latest read, or was never read; stale values are
the last good ones. No read runs past the tick's limit, so a lost reply costs one stale joint,
not a deadline. Alarm shutdowns, brown-outs and lost servos are recovered without stopping the
bus. Parts: `hal.bus_worker`, `hal.read_cost`, `hal.alarm_recovery`, `hal.servo_track`.

Usage, the tick and recovery: docs/design/servo-bus.md ("The HAL: usage, the tick, recovery").
"""
from __future__ import annotations

import time
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from typing import Callable, Collection, Mapping

import numpy as np

from gait.robot import JOINT_NAMES, LEG_NAMES, Robot
from hal.alarm_recovery import RecoveryPolicy
from hal.ax12 import CENTER_TICK, JointMap, ticks_to_load
from hal.bus_schedule import FTDI, BusSchedule, BusTiming
from hal.bus_worker import BusStats, BusWorker
from hal.dynamixel import DriverError, DynamixelBus, RamSettings, SelfCheckReport
from hal.interface import HAL, N_JOINTS, HealthSource, JointSample, ServoHealth
from hal.protocol1 import decode_error
from hal.servo_track import ServoTrack

__all__ = [
    "BusStats", "DynamixelHAL", "DynamixelHALError", "RecoveryPolicy", "SelfCheckFailed", "ServoHealth",
    "angle_limit_ticks", "ram_settings",
]

NEVER = np.iinfo(np.int32).max  # the age of a joint never read


class DynamixelHALError(RuntimeError):
    """The servo buses cannot be used (port, self-check, dead adapter); the message says why."""


class SelfCheckFailed(DynamixelHALError):
    """The robot is not fit to start; `reports` holds each bus's self-check."""

    def __init__(self, message: str, reports: Mapping[str, SelfCheckReport]):
        super().__init__(message)
        self.reports = dict(reports)


def ram_settings(robot: Robot) -> RamSettings:
    """The RAM configuration of the robot description's servo table."""
    s = robot.servo
    return RamSettings(s.compliance_margin, s.compliance_margin, s.compliance_slope, s.compliance_slope,
                       0, s.torque_limit, s.punch)


def angle_limit_ticks(joint_map: JointMap) -> list[tuple[int, int]]:
    """(CW, CCW) Angle Limit in ticks per joint (canonical order): the joint limits through
    each joint's sign and offset. What commissioning writes into the servos' EEPROM."""
    lo, hi = joint_map.to_ticks(joint_map.lower), joint_map.to_ticks(joint_map.upper)
    return [(int(min(a, b)), int(max(a, b))) for a, b in zip(lo, hi)]



# --------------------------------------------------------------------------------------------
# The HAL


class DynamixelHAL(HAL):
    """The HAL protocol (hal.interface) over the robot's Dynamixel buses; see the module doc.

    robot:            the robot description (legs -> buses, servo IDs, signs, offsets, limits)
    ports:            bus name -> serial device, one per bus that has legs
    timing:           the schedule's cost model (FTDI at latency 1 ms by default; PTY for the
                      emulator); timing.timeout_s should match the packet timeout
    packet_timeout_ms: the driver's fixed per-packet timeout in the tick (default 3 ms, see
                      DynamixelBus); the start-up self-check uses check_timeout_ms instead
    budget, limit:    fractions of tick_s: what the reads plan to use, and by when every read
                      is over, timeouts included (BusSchedule)
    """

    kind = "dynamixel"
    health_source = HealthSource.POLLED

    def __init__(self, robot: Robot, ports: Mapping[str, str], *, timing: BusTiming = FTDI,
                 packet_timeout_ms: float | None = None, tick_s: float = 0.01, budget: float = 0.75,
                 limit: float = 0.8, health_period_s: float = 1.0, lost_after: int = 5, reprobe_every: int = 50,
                 recovery: RecoveryPolicy = RecoveryPolicy(), ram: RamSettings | None = None,
                 fix_return_delay: bool = False, check_timeout_ms: float = 50.0, read_timeout_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic):
        self.robot = robot
        self.joint_map = JointMap.from_robot(robot)
        legs_by_bus: dict[str, dict[int, list[int]]] = {}
        for leg in robot.legs:
            legs_by_bus.setdefault(leg.bus, {})[leg.index] = [leg.index * 3 + j for j in range(len(JOINT_NAMES))]
        unknown = sorted(set(ports) - set(legs_by_bus))
        if unknown:
            raise ValueError(f"ports: no legs on bus(es) {', '.join(unknown)}; buses are {', '.join(legs_by_bus)}")
        missing = [b for b in legs_by_bus if b not in ports]
        if missing:
            b = missing[0]
            legs = ", ".join(LEG_NAMES[i] for i in legs_by_bus[b])
            raise ValueError(f"ports: no port for bus {b!r} (legs {legs})")
        if lost_after < 1 or reprobe_every < 1:
            raise ValueError("lost_after and reprobe_every must be >= 1")
        self.ports = dict(ports)
        self.ram = ram if ram is not None else ram_settings(robot)
        self.recovery = recovery
        self.lost_after = lost_after
        self.fix_return_delay = fix_return_delay
        self.check_timeout_ms = check_timeout_ms
        self.read_timeout_s = read_timeout_s
        self.clock = clock
        self._legs_by_bus = legs_by_bus
        self._schedule_args = dict(timing=timing, tick_s=tick_s, budget=budget, limit=limit, health_period_s=health_period_s,
                                   reprobe_every=reprobe_every)
        for legs in legs_by_bus.values():  # a timing that cannot fit a tick fails here, not at open()
            BusSchedule(legs, **self._schedule_args)
        # lost servos and re-probes are the HAL's business (per tick schedule), not the driver's
        self._driver_args = dict(packet_timeout_ms=packet_timeout_ms, ram=self.ram)
        names = JointMap.names()
        bus_of = {j: leg.bus for leg in robot.legs for j in legs_by_bus[leg.bus][leg.index]}
        self._tracks = [ServoTrack(j, int(self.joint_map.ids[j]), bus_of[j]) for j in range(N_JOINTS)]
        self._names = names
        self._workers: dict[str, BusWorker] = {}
        self._writes: list[Future] = []
        self._swinging: frozenset[int] = frozenset()
        self._goal_ticks: np.ndarray | None = None
        self._reapply_pending = False
        self._last_reapply = -np.inf
        self.torque_on = False
        self.held_at_open = False  # open() found servos holding torque (a robot left standing)
        self.tick = 0
        self.is_open = False
        self.self_check_reports: dict[str, SelfCheckReport] = {}

    # ---- lifecycle -------------------------------------------------------------------------

    def open(self) -> None:
        """Open every bus, self-check it, read every servo once and send the RAM settings:
        torque off (the inactive state), unless servos were found holding torque
        (`held_at_open`: a robot left standing), which then hold their present positions.

        Raises DynamixelHALError when a port cannot be used, SelfCheckFailed (with the
        formatted reports) when a bus is not fit to start; nothing is left open then."""
        if self.is_open:
            return
        limits = angle_limit_ticks(self.joint_map)
        try:
            for name, legs in self._legs_by_bus.items():
                tracks = [t for t in self._tracks if t.bus == name]
                bus = DynamixelBus(self.ports[name], [t.servo_id for t in tracks], **self._driver_args)
                self._workers[name] = BusWorker(name, bus, tracks, BusSchedule(legs, **self._schedule_args), self)
            checks = {name: w.thread.submit(w.open_and_check, {t.servo_id: limits[t.joint] for t in w.tracks.values()},
                                            self.fix_return_delay, self.check_timeout_ms)
                      for name, w in self._workers.items()}
            for name, f in checks.items():
                try:
                    self.self_check_reports[name] = f.result()
                except DriverError as exc:
                    raise DynamixelHALError(f"servo bus {name}: {exc}") from None
            bad = {n: r for n, r in self.self_check_reports.items() if not r.ok}
            if bad:
                raise SelfCheckFailed(self._refusal(bad), self.self_check_reports)
            now = self.clock()
            held = [f.result() for f in [w.thread.submit(w.prime, now) for w in self._workers.values()]]
            self.torque_on = self.held_at_open = any(held)
        except BaseException:
            self._shutdown(torque_off=False)
            raise
        self.is_open = True

    def _refusal(self, bad: Mapping[str, SelfCheckReport]) -> str:
        lines = [f"robot not fit to start: servo self-check failed on bus {', '.join(bad)}"]
        for name, report in bad.items():
            lines.append(f"[bus {name} on {self.ports[name]}]")
            lines += ["  " + line for line in report.format().splitlines()]
        return "\n".join(lines)

    def close(self) -> None:
        """Torque off, stop the bus threads, close the ports (safe to call twice)."""
        self._shutdown(torque_off=self.is_open)
        self.is_open = False
        self.torque_on = False

    def _shutdown(self, torque_off: bool) -> None:
        futures = [w.thread.submit(w.close, torque_off) for w in self._workers.values()]
        for f in futures:
            try:
                f.result(timeout=self.read_timeout_s)
            except Exception:  # closing: a dead port must not keep the others open
                pass
        for w in self._workers.values():
            w.thread.stop()
        self._workers.clear()

    def torque(self, enabled: bool) -> None:
        """Torque on (RAM settings re-sent first; without a goal written yet the joints hold
        where they are) or off, on every bus."""
        self._require_open()
        hold = self._goal_ticks is None
        self._wait([w.thread.submit(w.set_torque, bool(enabled), hold) for w in self._workers.values()])
        self.torque_on = bool(enabled)

    # ---- the tick --------------------------------------------------------------------------

    def set_swinging(self, legs: Collection[int]) -> None:
        """Legs (indices 0..5, LEG_NAMES order) in swing from this tick: read every tick."""
        legs = frozenset(int(i) for i in legs)
        if any(not 0 <= i < len(LEG_NAMES) for i in legs):
            raise ValueError(f"swinging legs must be indices 0..{len(LEG_NAMES) - 1}, got {sorted(legs)}")
        self._swinging = legs

    def read(self) -> JointSample:
        t0 = time.perf_counter()  # the tick's read phase: the schedule's budget and limit count from here
        self._require_open()
        self.tick += 1
        now = self.clock()
        reapply = self._reapply_pending and now - self._last_reapply >= self.recovery.reapply_interval_s
        if reapply:
            self._reapply_pending, self._last_reapply = False, now
        self._wait(self._writes)  # last tick's goal writes ran before this tick's reads anyway
        self._writes = []
        self._wait([w.thread.submit(w.cycle, self.tick, self._swinging, now, reapply, t0)
                    for w in self._workers.values()])
        for name, w in self._workers.items():
            if w.stats.failed_ticks >= 3:
                raise DynamixelHALError(f"servo bus {name} ({self.ports[name]}): the port fails every transaction")
            if w.brownout_suspected:
                w.brownout_suspected = False
                self._reapply_pending = True
        return self._sample(now)

    def _sample(self, now: float) -> JointSample:
        ticks = np.empty(N_JOINTS)
        age = np.empty(N_JOINTS, dtype=np.int32)
        ok = np.empty(N_JOINTS, dtype=bool)
        misses = np.empty(N_JOINTS, dtype=np.int32)
        fallback = self._goal_ticks
        for j, t in enumerate(self._tracks):
            # silences in a row (a cut-short read does not count); a servo declared lost
            # counts as never answering until it does
            misses[j] = NEVER if t.lost else t.timeouts
            if t.position is None:
                ticks[j] = CENTER_TICK if fallback is None else fallback[j]
                age[j], ok[j] = NEVER, False
            else:
                ticks[j] = t.position
                age[j] = self.tick - t.good_tick
                ok[j] = t.answered and not t.lost
        return JointSample(now, self.joint_map.to_joint(ticks), age, ok, misses)

    def write(self, goals: np.ndarray) -> None:
        """Goals (18,) rad, clipped to the joint limits; one SYNC_WRITE per bus, queued on the
        bus threads (it goes out before the next tick's reads)."""
        self._require_open()
        q = np.asarray(goals, dtype=float)
        if q.shape != (N_JOINTS,):
            raise ValueError(f"goals: expected shape ({N_JOINTS},), got {q.shape}")
        if not np.isfinite(q).all():
            raise ValueError("goals: contain non-finite values")
        jm = self.joint_map
        ticks = jm.to_ticks(np.clip(q, jm.lower, jm.upper))
        self._goal_ticks = ticks
        for w in self._workers.values():
            goals_by_id = {t.servo_id: int(ticks[j]) for j, t in w.tracks.items()}
            self._writes.append(w.thread.submit(w.write_goals, goals_by_id))

    def _wait(self, futures: list[Future]) -> None:
        deadline = time.monotonic() + self.read_timeout_s
        for f in futures:
            try:
                f.result(timeout=max(0.0, deadline - time.monotonic()))
            except FutureTimeout:
                raise DynamixelHALError(f"servo bus did not finish its transactions within "
                                        f"{self.read_timeout_s:g} s") from None

    def _require_open(self) -> None:
        if not self.is_open:
            raise DynamixelHALError("the Dynamixel HAL is not open")

    def limit_torque(self, joint: int, fraction: float) -> bool:
        """Torque Limit of one servo := fraction (0..1] of the robot description's (the safety
        watch: a hot or overloaded servo gets less before the AX-12 shuts itself down). Goes out
        on its bus before the next tick's reads, and stays through brown-out re-sends and alarm
        recoveries. False if the servo is lost (nothing to tell it)."""
        self._require_open()
        if not 0.0 < fraction <= 1.0:
            raise ValueError(f"torque fraction must be in (0, 1], got {fraction}")
        t = self._tracks[joint]
        if t.lost:
            return False
        t.limit_fraction = float(fraction)
        w = self._workers[t.bus]
        value = t.torque_limit_ticks(self.ram).to_bytes(2, "little")
        if t.shutdown_since is None:  # in alarm shutdown its recovery writes the new limit
            self._writes.append(w.thread.submit(w.bus.sync_write, 34, 2, {t.servo_id: value}))
        return True

    # ---- telemetry -------------------------------------------------------------------------

    def health(self) -> tuple[ServoHealth, ...]:
        """Latest voltage/temperature/load/error bits per servo, canonical joint order. Callable
        from any thread (values may be a tick apart)."""
        out = []
        for t in self._tracks:
            out.append(ServoHealth(
                self._names[t.joint], t.bus, t.servo_id,
                None if t.voltage is None else t.voltage / 10.0, t.temperature,
                None if t.load is None else float(ticks_to_load(t.load)),
                t.error, decode_error(t.error), t.shutdown_since is not None, t.lost,
                None if t.health_tick is None else self.tick - t.health_tick, t.recoveries))
        return tuple(out)

    def bus_stats(self) -> dict[str, BusStats]:
        return {name: w.snapshot(self.ports[name]) for name, w in self._workers.items()}

    def bus_thread_ids(self) -> dict[str, int | None]:
        """Native thread IDs of the bus threads (to give them the control loop's priority)."""
        return {name: w.thread.native_id for name, w in self._workers.items()}

    def __enter__(self) -> "DynamixelHAL":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
