"""The HAL over the real servo buses: one `DynamixelBus` per bus, each served by its own thread.

    hal = DynamixelHAL(robot, {"left": "/dev/scarab-left", "right": "/dev/scarab-right"})
    hal.open()                  # self-check of every bus; refuses a robot not fit to start
    hal.torque(True)
    while running:
        hal.set_swinging(legs)  # which legs swing this tick: they are read every tick
        sample = hal.read()     # both buses read in parallel, per the tick schedule
        hal.write(goals)        # one SYNC_WRITE per bus, queued on the bus thread
    hal.close()                 # torque off

Per tick each bus thread performs the reads `hal.bus_schedule.BusSchedule` plans (swinging
legs every tick, stance legs round-robin, a health read now and then) and the HAL assembles
the 18 joints: `age` = ticks since that joint's last good read, `ok` = False for a joint whose
servo is lost, did not answer its latest read, or was never read. Stale values are the last
good ones. A stance read that would end past the bus budget (after a timeout, or on a bus
slower than planned: each bus measures its read cost) is left for the next tick (`BusStats.cut`)
rather than making the tick overrun. And no read of any kind runs past the tick's limit: one
is started only if an answer fits before it, and waits at most until it (`BusStats.limit_cut`,
`shortened`), so a lost or mangled reply late in a tick costs one stale joint, not a deadline.

Recovery, without stopping the bus:
* alarm shutdown (overload/overheat zero the Torque Limit): detected from the status error
  byte of any read, reported in `health()`; after `RecoveryPolicy.cooldown_s`, and for overheat
  once the temperature is below `resume_below_c`, the Torque Limit is written again;
* brown-out (RAM back to defaults, torque off): detected by a health read whose RAM state is
  not what was set; the RAM settings (and torque, if on) are re-sent to every bus;
* lost servo (`lost_after` timeouts in a row): skipped, re-probed every `reprobe_every` ticks.
"""
from __future__ import annotations

import enum
import queue
import threading
import time
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from typing import Callable, Collection, Mapping

import numpy as np

from gait.robot import JOINT_NAMES, LEG_NAMES, Robot
from hal.ax12 import CENTER_TICK, JointMap, ticks_to_load
from hal.bus_schedule import FTDI, HEALTH, POSITION, BusSchedule, BusTiming, ReadKind
from hal.dynamixel import Comm, DriverError, DynamixelBus, RamSettings, Reply, SelfCheckReport
from hal.interface import HAL, N_JOINTS, HealthSource, JointSample, ServoHealth
from hal.protocol1 import ErrorBit, decode_error

__all__ = [
    "BusStats", "DynamixelHAL", "DynamixelHALError", "RecoveryPolicy", "SelfCheckFailed", "ServoHealth",
    "angle_limit_ticks", "ram_settings",
]

SHUTDOWN_MASK = int(ErrorBit.OVERHEAT | ErrorBit.OVERLOAD)  # factory Alarm Shutdown (18) = 0x24
NEVER = np.iinfo(np.int32).max  # the age of a joint never read
MAX_CUT_WAIT = 4  # ticks a stance read may be put off (the schedule's own wait is <= 3)
READ_COST_GAIN = 0.1  # weight of the newest answered read in the bus's measured read cost
READ_DEV_GAIN = 0.25  # ... and in its mean deviation (RFC 6298's RTTVAR gain)
RTO_DEV_K = 4.0  # a silence that long after the request is evidence (see _read)
READ_DEV_K = 1.0  # a read starts only if its usual cost + K deviations is left before the limit
# (a read that then misses is cut short at the limit, never later: K trades a few such misses
# for reads that fit; measured on the pty emulator, deviations run 0.1-0.7 ms)


class DynamixelHALError(RuntimeError):
    """The servo buses cannot be used (port, self-check, dead adapter); the message says why."""


class SelfCheckFailed(DynamixelHALError):
    """The robot is not fit to start; `reports` holds each bus's self-check."""

    def __init__(self, message: str, reports: Mapping[str, SelfCheckReport]):
        super().__init__(message)
        self.reports = dict(reports)


@dataclass(frozen=True)
class RecoveryPolicy:
    cooldown_s: float = 5.0  # after an alarm shutdown, before the Torque Limit is rewritten
    resume_below_c: float = 65.0  # overheat: and not before the servo is this cool
    max_attempts: int = 5  # automatic recoveries per servo; then it stays off (health shows it)
    reapply_interval_s: float = 0.5  # at most one RAM re-send per this interval (brown-out)


@dataclass(frozen=True)
class BusStats:
    bus: str
    port: str
    ticks: int
    reads: int
    timeouts: int
    corrupt: int  # a reply came, but not a valid status for the request
    refused: int  # the servo answered with an instruction/range error and no data
    failed: int  # the port itself failed (serial error)
    lost: tuple[int, ...]  # servo IDs marked lost now
    reprobes: int
    deferred: int  # swinging-joint reads that did not fit a tick's budget
    shutdowns: int  # alarm shutdowns detected
    recoveries: int  # Torque Limit rewrites after a shutdown
    ram_reapplied: int  # RAM re-sends after a brown-out
    last_read_s: float  # the latest tick's reads on this bus
    last_write_s: float  # its goal write
    last_cycle_s: float  # reads + goal write of the latest tick that wrote goals
    max_cycle_s: float
    over_budget: int  # ticks whose cycle exceeded the schedule's budget
    estimated_cycle_s: float  # the schedule's estimate of the latest tick
    cut: int = 0  # stance reads left for the next tick: they would have ended past the bus budget
    read_s: float = 0.0  # the measured cost of an answered position read on this bus
    limit_cut: int = 0  # reads of any kind not started: too close to the tick's limit (in `cut` too)
    shortened: int = 0  # reads given less than the packet timeout: what was left before the limit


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
# One servo as the HAL knows it (pure bookkeeping)


class Outcome(enum.Enum):
    OK = "ok"
    TIMEOUT = "timeout"
    CORRUPT = "corrupt"
    REFUSED = "refused"
    FAILED = "failed"


@dataclass
class _Track:
    joint: int
    servo_id: int
    bus: str
    position: int | None = None  # ticks, last good
    good_tick: int | None = None
    answered: bool = False  # the latest read got a reply
    timeouts: int = 0  # consecutive
    lost: bool = False
    error: int = 0
    voltage: int | None = None  # 0.1 V
    temperature: int | None = None
    load: int | None = None  # register value, bit 10 = CW
    torque_enable: int | None = None
    torque_limit: int | None = None
    compliance: bytes | None = None  # registers 26..29
    moving_speed: int | None = None
    health_tick: int | None = None
    health_at: float | None = None  # clock time of the latest health read
    shutdown_since: float | None = None
    recoveries: int = 0
    limit_fraction: float = 1.0  # of the robot's Torque Limit: the safety watch's reduction

    def torque_limit_ticks(self, ram: RamSettings) -> int:
        """The Torque Limit register this servo should hold (when not in alarm shutdown)."""
        return int(round(ram.torque_limit * self.limit_fraction))

    def record(self, reply: Reply, kind: ReadKind, tick: int, now: float, lost_after: int,
               short: bool = False) -> tuple[Outcome, bool]:
        """Take in the reply to a READ of `kind`; returns (outcome, came_back) where came_back
        means the servo answers again after timing out. short: the tick's limit cut the read's
        wait below what a present servo needs (see _BusWorker._read), so its silence says nothing
        about the servo and does not count towards lost."""
        if reply.comm in (Comm.TIMEOUT, Comm.FAILED):
            self.timeouts += reply.comm is Comm.FAILED or not short
            self.answered = False
            self.lost = self.lost or self.timeouts >= lost_after
            return (Outcome.TIMEOUT if reply.comm is Comm.TIMEOUT else Outcome.FAILED), False
        came_back = self.timeouts > 0 or self.lost
        self.timeouts, self.lost, self.answered = 0, False, True
        if reply.comm is not Comm.OK:
            return Outcome.CORRUPT, came_back
        self.error = reply.error
        if len(reply.data) != kind.length:
            return Outcome.REFUSED, came_back
        d = reply.data
        if kind is POSITION:
            self.position = d[0] | d[1] << 8
        else:  # HEALTH, registers 24..43
            self.torque_enable = d[0]
            self.compliance = bytes(d[2:6])
            self.moving_speed = d[8] | d[9] << 8
            self.torque_limit = d[10] | d[11] << 8
            self.position = d[12] | d[13] << 8
            self.load = d[16] | d[17] << 8
            self.voltage, self.temperature = d[18], d[19]
            self.health_tick, self.health_at = tick, now
        self.good_tick = tick
        return Outcome.OK, came_back

    def ram_reset(self, ram: RamSettings, torque_on: bool) -> bool:
        """The latest health read shows RAM not as set: the servo lost power since."""
        if self.torque_enable is None:
            return False
        wanted = bytes((ram.cw_compliance_margin, ram.ccw_compliance_margin, ram.cw_compliance_slope,
                        ram.ccw_compliance_slope))
        return (self.torque_enable != int(torque_on) or self.compliance != wanted
                or self.moving_speed != ram.moving_speed)


# --------------------------------------------------------------------------------------------
# A thread per bus


class _BusThread:
    """Runs submitted calls one after the other on its own thread (the bus is used from it only)."""

    def __init__(self, name: str):
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    @property
    def native_id(self) -> int | None:
        return self._thread.native_id

    def submit(self, fn: Callable, *args) -> Future:
        future: Future = Future()
        self._queue.put((future, fn, args))
        return future

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            future, fn, args = item
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(fn(*args))
            except BaseException as exc:  # handed to whoever waits on the future
                future.set_exception(exc)

    def stop(self, timeout: float = 5.0) -> None:
        self._queue.put(None)
        self._thread.join(timeout)


@dataclass
class _Counters:
    ticks: int = 0
    reads: int = 0
    timeouts: int = 0
    corrupt: int = 0
    refused: int = 0
    failed: int = 0
    reprobes: int = 0
    deferred: int = 0
    shutdowns: int = 0
    recoveries: int = 0
    ram_reapplied: int = 0
    last_read_s: float = 0.0
    last_write_s: float = 0.0
    last_cycle_s: float = 0.0
    max_cycle_s: float = 0.0
    over_budget: int = 0
    estimated_cycle_s: float = 0.0
    failed_ticks: int = 0  # consecutive ticks in which every transaction failed at the port
    cut: int = 0
    limit_cut: int = 0
    shortened: int = 0


class _BusWorker:
    """One bus: its driver, schedule and servo tracks. Every method runs on the bus thread."""

    def __init__(self, name: str, bus: DynamixelBus, tracks: list[_Track], schedule: BusSchedule,
                 hal: "DynamixelHAL"):
        self.name = name
        self.bus = bus
        self.tracks = {t.joint: t for t in tracks}
        self.schedule = schedule
        self.hal = hal
        self.stats = _Counters()
        self.urgent: set[int] = set()
        self.brownout_suspected = False
        self.thread = _BusThread(f"servo bus {name}")
        # What an answered read really takes on this bus, per kind (starts at the timing model):
        # a slower adapter or a loaded host makes the plan's estimate too short, and the clock
        # decides with this (see cycle)
        self.read_s = {kind: schedule.timing.read_s(kind) for kind in (POSITION, HEALTH)}
        self.read_dev = {kind: 0.25 * v for kind, v in self.read_s.items()}
        self.timeout_s = bus.packet_timeout_ms / 1e3

    # ---- set-up ----------------------------------------------------------------------------

    def open_and_check(self, angle_limits: Mapping[int, tuple[int, int]], fix_return_delay: bool,
                       check_timeout_ms: float) -> SelfCheckReport:
        # The self-check runs on its own, patient connection: with the tick's few-ms timeout a
        # reply delayed by a busy host would arrive after the retry and pass for a duplicate ID.
        # A failed check is confirmed by a second one: a wrong ID or an absent servo stays, a
        # reply late beyond even that timeout does not.
        with DynamixelBus(self.bus.port_name, self.bus.ids, packet_timeout_ms=check_timeout_ms,
                          ram=self.bus.ram) as checker:
            report = checker.self_check(fix_return_delay=fix_return_delay, angle_limits=angle_limits)
            if not report.ok:
                time.sleep(0.05)  # let stragglers arrive; the SDK clears them before the next packet
                report = checker.self_check(fix_return_delay=fix_return_delay, angle_limits=angle_limits)
        self.bus.open()
        return report

    def prime(self, now: float) -> bool:
        """One health read of every servo (each joint starts with a value), then the RAM
        settings out. Returns whether any servo was holding torque: a robot a previous daemon
        left standing (killed by the watchdog, a crash). Such a robot is not dropped: every
        servo is told to hold where it is and torque stays on; the caller decides what next."""
        for t in self.tracks.values():
            self._read(t, HEALTH, 0, now, reprobe=False)
        held = any(t.torque_enable for t in self.tracks.values())
        if held:  # goals first, so no servo moves when its torque comes (back) on
            self.bus.write_goals({t.servo_id: t.position for t in self.tracks.values() if t.position is not None})
        self.write_ram(torque_on=held)
        if held:
            for t in self.tracks.values():
                self._read(t, HEALTH, 0, now, reprobe=False)  # see the RAM as it now is
        return held

    # ---- the tick --------------------------------------------------------------------------

    def cycle(self, tick: int, swinging: frozenset[int], now: float, reapply: bool,
              t0: float | None = None) -> None:
        """The tick's reads. t0: perf_counter() when the tick's read phase began (the HAL's
        read()); the schedule's budget and limit count from there."""
        if t0 is None:
            t0 = time.perf_counter()
        hal = self.hal
        if reapply:
            self.write_ram(hal.torque_on)
            self.stats.ram_reapplied += 1
        if hal.torque_on:
            self._recover(now)
        lost = [j for j, t in self.tracks.items() if t.lost]
        plan = self.schedule.plan(tick, swinging, lost, self.urgent)
        failed = 0
        budget, limit, cut = self.schedule.budget_s, self.schedule.limit_s, []
        s = self.stats
        reads_before = s.reads
        for k, r in self._ordered(plan, tick):
            # The plan holds when every servo answers as fast as the timing model says. A
            # timeout costs the packet timeout (~3 ms) the plan did not count, and a slow bus
            # (adapter, loaded host) costs more per read than planned: the clock decides.
            # Soft: a stance read that would end past the bus budget at this bus's measured read
            # cost waits for the next tick. Swinging joints (the first plan.must reads), a
            # re-probe (planned within the budget) and a joint already kept waiting MAX_CUT_WAIT
            # ticks (so a run of timeouts or a slow bus cannot starve a stance leg into stale
            # data) are exempt. Hard, for every read: none may run past the tick's limit. A read
            # starts only if an answer at this bus's usual cost plus READ_DEV_K deviations fits
            # before the limit, and it waits at most until the limit: a lost or mangled reply
            # late in the tick costs a stale joint (its age says so), never a missed deadline.
            elapsed = time.perf_counter() - t0
            left = limit - elapsed
            need = min(self._answer_s(r.kind, READ_DEV_K), self.timeout_s)
            # the tick's first read always goes out (if any time is left): a cost estimate that
            # a host stall blew up past the limit must be measured down again, not starve the bus
            if left < need and (s.reads > reads_before or left <= 0.0):
                cut.append(r.joint)
                s.limit_cut += 1
                continue
            if k >= plan.must and not r.reprobe and self.schedule.waited(r.joint, tick) < MAX_CUT_WAIT and \
                    elapsed + self.read_s[r.kind] > budget:
                cut.append(r.joint)
                continue
            cap = None
            if left < self.timeout_s:
                cap = left
                s.shortened += 1
            outcome = self._read(self.tracks[r.joint], r.kind, tick, now, r.reprobe, cap)
            failed += outcome is Outcome.FAILED
            if outcome is Outcome.OK and not r.reprobe:
                # bounded by the packet timeout and the limit: one read across a host stall must
                # not make the next ones look unaffordable for long
                took = min(time.perf_counter() - t0 - elapsed, self.timeout_s, limit)
                err = took - self.read_s[r.kind]
                self.read_s[r.kind] += READ_COST_GAIN * err
                self.read_dev[r.kind] += READ_DEV_GAIN * (abs(err) - self.read_dev[r.kind])
        if cut:
            self.schedule.cut(cut)
            s.cut += len(cut)
        s.ticks += 1
        s.deferred += len(plan.deferred)
        s.estimated_cycle_s = plan.estimated_s
        s.failed_ticks = s.failed_ticks + 1 if plan.reads and failed == len(plan.reads) else 0
        s.last_read_s = time.perf_counter() - t0
        s.max_cycle_s = max(s.max_cycle_s, s.last_read_s)

    def _ordered(self, plan, tick: int) -> list:
        """(k, read) in the order to perform them; k < plan.must marks a swinging joint. The
        stance joint kept waiting longest, once it has waited MAX_CUT_WAIT ticks, goes first:
        the tick's limit cuts whatever is last, and a bus that runs late for a whole swing
        (a slow host) would otherwise starve the stance legs into a stale-data stop (seen in
        the soak: a stance coxa unread for 0.5 s). One per tick, so the swing reads keep the
        rest of the tick."""
        reads = list(enumerate(plan.reads))
        waits = [(self.schedule.waited(r.joint, tick), -k) for k, r in reads[plan.must:] if not r.reprobe]
        overdue = [w for w in waits if w[0] >= MAX_CUT_WAIT]
        if not overdue:
            return reads
        first = -max(overdue)[1]
        return [reads[first]] + reads[:first] + reads[first + 1:]

    def _answer_s(self, kind: ReadKind, k_dev: float) -> float:
        """How long an answer to a read of `kind` takes on this bus: measured cost + k_dev
        measured deviations."""
        return self.read_s[kind] + k_dev * self.read_dev[kind]

    def _read(self, t: _Track, kind: ReadKind, tick: int, now: float, reprobe: bool,
              cap_s: float | None = None) -> Outcome:
        reply = self.bus.read(t.servo_id, kind.address, kind.length,
                              timeout_ms=None if cap_s is None else 1e3 * cap_s)
        # A silence counts towards "lost" only if the read waited long enough for a servo that
        # is there to answer: this bus's answer time plus 4 deviations (TCP's retransmission
        # timeout, RFC 6298), or the timing's timeout if that is shorter. A read cut shorter
        # proves nothing, and stance reads late in a tick are cut shorter than the full timeout
        # as a rule: were those silences ignored, a servo read only there would never be lost.
        short = cap_s is not None and cap_s < min(self.schedule.timing.timeout_s, self._answer_s(kind, RTO_DEV_K))
        outcome, came_back = t.record(reply, kind, tick, now, self.hal.lost_after, short=short)
        s = self.stats
        s.reads += 1
        s.reprobes += reprobe
        if outcome is Outcome.TIMEOUT:
            s.timeouts += 1
        elif outcome is Outcome.CORRUPT:
            s.corrupt += 1
        elif outcome is Outcome.REFUSED:
            s.refused += 1
        elif outcome is Outcome.FAILED:
            s.failed += 1
        if outcome in (Outcome.TIMEOUT, Outcome.FAILED, Outcome.CORRUPT):
            return outcome
        if came_back:
            self.urgent.add(t.joint)  # back after a silence: was it a brown-out?
        health = kind is HEALTH and outcome is Outcome.OK
        self._watch_alarm(t, now, health)
        if health:
            self.urgent.discard(t.joint)
            if t.ram_reset(self.hal.ram, self.hal.torque_on):
                self.brownout_suspected = True
        return outcome

    def _watch_alarm(self, t: _Track, now: float, health: bool) -> None:
        # AX-12 shutdown: Torque Limit := 0 on an alarm in the Shutdown mask; every status
        # carries the alarm bits, a health read also shows the zeroed limit
        alarm = bool(t.error & SHUTDOWN_MASK) or (health and t.torque_limit == 0)
        if alarm and t.shutdown_since is None:
            t.shutdown_since = now
            self.stats.shutdowns += 1
            self.urgent.add(t.joint)  # its temperature and torque limit, next tick
        elif not alarm and health and t.torque_limit:
            t.shutdown_since = None  # healthy again (recovered, or power-cycled)

    def _recover(self, now: float) -> None:
        """Rewrite the Torque Limit of servos whose shutdown has cooled down long enough."""
        policy = self.hal.recovery
        ready = []
        for t in self.tracks.values():
            if t.shutdown_since is None or t.lost or t.recoveries >= policy.max_attempts:
                continue
            cooled_at = t.shutdown_since + policy.cooldown_s
            if now < cooled_at:
                continue
            if t.health_at is None or t.health_at < cooled_at:
                self.urgent.add(t.joint)  # a fresh temperature first
                continue
            if t.temperature is not None and t.temperature >= policy.resume_below_c:
                continue
            ready.append(t)
        if ready:
            ram = self.hal.ram
            self.bus.sync_write(34, 2, {t.servo_id: t.torque_limit_ticks(ram).to_bytes(2, "little") for t in ready})
            for t in ready:
                t.recoveries += 1
                t.shutdown_since = None
                t.error &= ~SHUTDOWN_MASK
            self.stats.recoveries += len(ready)

    # ---- writes ----------------------------------------------------------------------------

    def write_goals(self, goals: dict[int, int]) -> None:
        t0 = time.perf_counter()
        self.bus.write_goals(goals)
        s = self.stats
        s.last_write_s = time.perf_counter() - t0
        s.last_cycle_s = s.last_read_s + s.last_write_s
        s.max_cycle_s = max(s.max_cycle_s, s.last_cycle_s)
        if s.last_cycle_s > self.schedule.budget_s:
            s.over_budget += 1

    def write_ram(self, torque_on: bool) -> None:
        """RAM settings by SYNC_WRITE (no replies, no tick-sized cost); torque last."""
        ram, ids = self.hal.ram, [t.servo_id for t in self.tracks.values()]
        shut = {t.servo_id for t in self.tracks.values() if t.shutdown_since is not None}
        for address, data in ram.blocks():
            if address == 32:  # Moving Speed + Torque Limit: each servo its own (reduced) limit;
                # a servo in alarm shutdown keeps Torque Limit 0 until its recovery is due
                self.bus.sync_write(address, len(data), {
                    t.servo_id: data[:2] + t.torque_limit_ticks(ram).to_bytes(2, "little")
                    for t in self.tracks.values() if t.servo_id not in shut})
                continue
            self.bus.sync_write(address, len(data), {i: data for i in ids})
        self.bus.sync_write(24, 1, {i: (int(torque_on),) for i in ids})

    def set_torque(self, enabled: bool, hold: bool) -> None:
        if enabled:
            self.write_ram(torque_on=False)
            if hold:  # no goal written yet: hold where the joints are, do not jump to old goals
                self.bus.write_goals({t.servo_id: t.position for t in self.tracks.values() if t.position is not None})
        self.bus.set_torque(enabled)

    def close(self, torque_off: bool) -> None:
        try:
            if torque_off:
                self.bus.set_torque(False)
        except DriverError:
            pass  # never opened
        finally:
            self.bus.close()

    def snapshot(self, port: str) -> BusStats:
        s = self.stats
        lost = tuple(sorted(t.servo_id for t in self.tracks.values() if t.lost))
        return BusStats(self.name, port, s.ticks, s.reads, s.timeouts, s.corrupt, s.refused, s.failed, lost,
                        s.reprobes, s.deferred, s.shutdowns, s.recoveries, s.ram_reapplied, s.last_read_s,
                        s.last_write_s, s.last_cycle_s, s.max_cycle_s, s.over_budget, s.estimated_cycle_s, s.cut,
                        self.read_s[POSITION], s.limit_cut, s.shortened)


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
        self._tracks = [_Track(j, int(self.joint_map.ids[j]), bus_of[j]) for j in range(N_JOINTS)]
        self._names = names
        self._workers: dict[str, _BusWorker] = {}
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
                self._workers[name] = _BusWorker(name, bus, tracks, BusSchedule(legs, **self._schedule_args), self)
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
