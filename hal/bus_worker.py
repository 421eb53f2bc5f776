"""One servo bus served by its own thread: the tick's reads, the goal write, the RAM settings.

`BusWorker` owns one `DynamixelBus`, its `BusSchedule` and the `ServoTrack`s of its servos;
every method runs on the bus's `BusThread`, which the HAL submits calls to. Per tick it
performs the reads the schedule plans, in order, as the tick's clock allows (see
`BusWorker.cycle`), and counts what happened (`BusStats`).
"""
from __future__ import annotations

import queue
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Mapping

from hal.alarm_recovery import mark_recovered, ready_to_recover, shutdown_seen, torque_limit_writes
from hal.bus_schedule import HEALTH, POSITION, BusSchedule, ReadKind
from hal.dynamixel import DriverError, DynamixelBus, SelfCheckReport
from hal.read_cost import ReadCost
from hal.servo_track import Outcome, ServoTrack

if TYPE_CHECKING:
    from hal.dynamixel_hal import DynamixelHAL

__all__ = ["MAX_CUT_WAIT", "BusStats", "BusThread", "BusWorker"]

MAX_CUT_WAIT = 4  # ticks a stance read may be put off (the schedule's own wait is <= 3)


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


class BusThread:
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


class BusWorker:
    """One bus: its driver, schedule and servo tracks. Every method runs on the bus thread."""

    def __init__(self, name: str, bus: DynamixelBus, tracks: list[ServoTrack], schedule: BusSchedule,
                 hal: "DynamixelHAL"):
        self.name = name
        self.bus = bus
        self.tracks = {t.joint: t for t in tracks}
        self.schedule = schedule
        self.hal = hal
        self.stats = _Counters()
        self.urgent: set[int] = set()
        self.brownout_suspected = False
        self.thread = BusThread(f"servo bus {name}")
        self.cost = ReadCost(schedule.timing, bus.packet_timeout_ms / 1e3)  # the clock decides with it

    # ---- set-up ----------------------------------------------------------------------------

    def open_and_check(self, angle_limits: Mapping[int, tuple[int, int]], fix_return_delay: bool,
                       check_timeout_ms: float) -> SelfCheckReport:
        """Self-check the bus, then open it for the tick. The check runs on its own, patient
        connection: with the tick's few-ms timeout a reply delayed by a busy host would arrive
        after the retry and pass for a duplicate ID. A failed check is confirmed by a second
        one: a wrong ID or an absent servo stays, a reply late beyond even that timeout does not."""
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
        s, cost = self.stats, self.cost
        reads_before = s.reads
        for k, r in self._ordered(plan, tick):
            # The clock decides (docs/design/servo-bus.md). Hard: no read runs past the tick's
            # limit; one starts only if an answer fits before it, and waits at most until it.
            # Soft: a stance read that would end past the budget waits for the next tick
            # (swinging joints, re-probes and joints kept MAX_CUT_WAIT ticks exempt).
            elapsed = time.perf_counter() - t0
            left = limit - elapsed
            # the tick's first read always goes out (if any time is left): a cost estimate that
            # a host stall blew up past the limit must be measured down again, not starve the bus
            if left < cost.start_needs_s(r.kind) and (s.reads > reads_before or left <= 0.0):
                cut.append(r.joint)
                s.limit_cut += 1
                continue
            if k >= plan.must and not r.reprobe and self.schedule.waited(r.joint, tick) < MAX_CUT_WAIT and \
                    elapsed + cost.read_s[r.kind] > budget:
                cut.append(r.joint)
                continue
            cap = None
            if left < cost.packet_timeout_s:
                cap = left
                s.shortened += 1
            outcome = self._read(self.tracks[r.joint], r.kind, tick, now, r.reprobe, cap)
            failed += outcome is Outcome.FAILED
            if outcome is Outcome.OK and not r.reprobe:
                cost.learn(r.kind, time.perf_counter() - t0 - elapsed, limit)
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
        the tick's limit cuts whatever is last, and a bus late for a whole swing must not
        starve a stance leg into stale data. One per tick, so the swing reads keep the rest
        of the tick (docs/design/servo-bus.md)."""
        reads = list(enumerate(plan.reads))
        waits = [(self.schedule.waited(r.joint, tick), -k) for k, r in reads[plan.must:] if not r.reprobe]
        overdue = [w for w in waits if w[0] >= MAX_CUT_WAIT]
        if not overdue:
            return reads
        first = -max(overdue)[1]
        return [reads[first]] + reads[:first] + reads[first + 1:]

    def _read(self, t: ServoTrack, kind: ReadKind, tick: int, now: float, reprobe: bool,
              cap_s: float | None = None) -> Outcome:
        reply = self.bus.read(t.servo_id, kind.address, kind.length,
                              timeout_ms=None if cap_s is None else 1e3 * cap_s)
        short = self.cost.proves_nothing(kind, cap_s)  # a silence then does not count towards lost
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
        if shutdown_seen(t, now, health):
            self.stats.shutdowns += 1
            self.urgent.add(t.joint)  # its temperature and torque limit, next tick
        if health:
            self.urgent.discard(t.joint)
            if t.ram_reset(self.hal.ram, self.hal.torque_on):
                self.brownout_suspected = True
        return outcome

    def _recover(self, now: float) -> None:
        """Rewrite the Torque Limit of servos whose shutdown has cooled down long enough."""
        ready = ready_to_recover(self.tracks.values(), self.hal.recovery, now, self.urgent)
        if ready:
            self.bus.sync_write(34, 2, torque_limit_writes(ready, self.hal.ram))
            mark_recovered(ready)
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
                        self.cost.read_s[POSITION], s.limit_cut, s.shortened)
