"""Which servo reads happen in one control tick on one bus, within the tick's bus-time budget.

Pure: no I/O, no clock; time is the tick number and the cost model below. The AX-12 has no sync
or bulk read, so every read is its own ~1 ms round trip and a 10 ms tick cannot read all 9
servos of a bus. Priority: every joint of a swinging leg every tick; one health read when due;
one re-probe of a lost servo; stance joints round-robin, least recently read first, in what is
left. The plan never exceeds the budget: swinging joints that do not fit are deferred (reported).

Details: docs/design/servo-bus.md ("What one tick reads").
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Collection, Mapping, Sequence

from hal.protocol1 import byte_time


@dataclass(frozen=True)
class ReadKind:
    name: str
    address: int
    length: int


POSITION = ReadKind("position", 36, 2)  # Present Position
# Torque Enable (24), compliance (26-29), Goal (30), Moving Speed (32), Torque Limit (34),
# Present Position/Speed/Load (36-41), Voltage (42), Temperature (43)
HEALTH = ReadKind("health", 24, 20)


@dataclass(frozen=True)
class BusTiming:
    """What bus time a transaction costs (s).

    transaction_s: one 2-byte READ round trip, host to host: ~1 ms on an FTDI adapter at
                   latency timer 1 ms (reference §4.3); the pty emulator: docs/design/servo-bus.md
    timeout_s:     what a READ that nobody answers costs (the driver's packet timeout)
    """

    transaction_s: float = 1.0e-3
    timeout_s: float = 3.0e-3
    baud: int = 1_000_000

    def __post_init__(self) -> None:
        if not self.transaction_s > 0 or not self.timeout_s > 0 or self.baud <= 0:
            raise ValueError(f"bus timing must be positive, got {self}")

    def read_s(self, kind: ReadKind) -> float:
        # the round trip is dominated by latency; longer replies add only their wire time
        return self.transaction_s + byte_time(max(0, kind.length - POSITION.length), self.baud)

    def sync_write_s(self, n_servos: int, length: int = 2) -> float:
        """A goal SYNC_WRITE has no reply: its wire time."""
        return byte_time(8 + n_servos * (1 + length), self.baud) if n_servos else 0.0


FTDI = BusTiming()  # the real robot: FTDI USB adapter, latency timer 1 ms
# the emulator on a pty in its own process (measured: docs/design/servo-bus.md)
PTY = BusTiming(transaction_s=0.5e-3)


@dataclass(frozen=True)
class ScheduledRead:
    joint: int  # canonical joint index (leg * 3 + joint)
    kind: ReadKind
    reprobe: bool = False  # the servo is lost: expect a timeout


@dataclass(frozen=True)
class TickPlan:
    tick: int
    reads: tuple[ScheduledRead, ...]  # in the order to perform them
    estimated_s: float  # bus time of the reads plus the goal sync write
    deferred: tuple[int, ...] = ()  # swinging joints that did not fit the budget
    must: int = 0  # the first `must` reads (the swinging joints) are done whatever the clock says

    def joints(self, kind: ReadKind | None = None) -> tuple[int, ...]:
        return tuple(r.joint for r in self.reads if kind is None or r.kind is kind)


class BusSchedule:
    """Plans the reads of one bus, tick by tick (see the module doc).

    legs:            leg index -> its joint indices, for the legs on this bus
    timing:          the cost model
    tick_s:          the control period
    budget:          fraction of the tick the bus may use; the rest is margin for a timeout,
                     the controller and thread hand-offs
    limit:           fraction of the tick by which every read must be over, timeouts included
                     (the HAL starts no read it cannot finish by then and shortens a late one)
    health_period_s: how often each servo's health registers are read
    reprobe_every:   ticks between re-probes of a lost servo

    Why 0.75 and 0.8: docs/design/servo-bus.md ("Timing model and tick fractions").
    """

    def __init__(self, legs: Mapping[int, Sequence[int]], timing: BusTiming = FTDI, *, tick_s: float = 0.01,
                 budget: float = 0.75, limit: float = 0.8, health_period_s: float = 1.0,
                 reprobe_every: int = 50):
        self.legs = {int(leg): tuple(int(j) for j in joints) for leg, joints in legs.items()}
        self.joints = tuple(j for leg in sorted(self.legs) for j in self.legs[leg])
        if not self.joints or len(set(self.joints)) != len(self.joints):
            raise ValueError(f"a bus schedule needs distinct joints, got {dict(self.legs)}")
        if not 0 < budget <= limit <= 1 or tick_s <= 0 or health_period_s <= 0 or reprobe_every < 1:
            raise ValueError("need 0 < budget <= limit <= 1; tick_s, health_period_s > 0; reprobe_every >= 1")
        self.timing = timing
        self.tick_s = tick_s
        self.budget_s = budget * tick_s
        self.limit_s = limit * tick_s
        self.write_s = timing.sync_write_s(len(self.joints))
        self.reprobe_every = reprobe_every
        if self.write_s + timing.read_s(HEALTH) > self.budget_s:
            raise ValueError(f"a {tick_s * 1e3:g} ms tick with a {budget:.0%} budget cannot hold one read "
                             f"({timing.read_s(HEALTH) * 1e3:.2f} ms) and the goal write")
        # health credit earned per tick: every servo once per health period
        self._health_rate = len(self.joints) * tick_s / health_period_s
        self._health_credit = 1.0  # the first tick reads one servo's health
        self._last_read = {j: -math.inf for j in self.joints}
        self._before: dict[int, float] = {}
        self._last_health = {j: -math.inf for j in self.joints}

    @property
    def capacity(self) -> int:
        """Position reads that fit one tick beside the goal write."""
        return int((self.budget_s - self.write_s) // self.timing.read_s(POSITION))

    def plan(self, tick: int, swinging: Collection[int] = (), lost: Collection[int] = (),
             urgent: Collection[int] = ()) -> TickPlan:
        """The reads of `tick`. swinging: leg indices in swing (others of this bus stand);
        lost: joints marked lost; urgent: joints whose health should be read as soon as possible."""
        timing = self.timing
        lost = set(lost)
        left = self.budget_s - self.write_s
        planned: dict[int, ScheduledRead] = {}
        order = lambda joints: sorted(joints, key=lambda j: (self._last_read[j], j))  # noqa: E731

        def take(j: int, kind: ReadKind, cost: float, reprobe: bool = False) -> bool:
            nonlocal left
            if cost > left + 1e-12:
                return False
            planned[j] = ScheduledRead(j, kind, reprobe)
            left -= cost
            return True

        swing = [j for leg in swinging for j in self.legs.get(leg, ()) if j not in lost]
        deferred = tuple(j for j in order(swing) if not take(j, POSITION, timing.read_s(POSITION)))
        must = len(planned)

        # one health read: an urgent servo first, else the least recently checked one when due
        candidates = [j for j in urgent if j in self._last_read and j not in lost]
        due = self._health_credit >= 1.0
        if not candidates and due:
            candidates = [j for j in self.joints if j not in lost]
        if candidates:
            j = min(candidates, key=lambda j: (self._last_health[j], j))
            extra = timing.read_s(HEALTH) - (timing.read_s(POSITION) if j in planned else 0.0)
            if extra <= left + 1e-12:
                left -= extra
                planned[j] = ScheduledRead(j, HEALTH)
                self._last_health[j] = tick
                if due:
                    self._health_credit -= 1.0
        self._health_credit = min(2.0, self._health_credit + self._health_rate)

        # a re-probe is reserved before the stance reads (they would always fill the budget)
        # but performed last: if it times out, it delays nothing else
        probe = None
        stale = [j for j in order(lost) if j in self._last_read and tick - self._last_read[j] >= self.reprobe_every]
        if stale and timing.timeout_s <= left + 1e-12:
            probe = ScheduledRead(stale[0], POSITION, reprobe=True)
            left -= timing.timeout_s

        for j in order(j for j in self.joints if j not in lost and j not in planned):
            if not take(j, POSITION, timing.read_s(POSITION)):
                break
        if probe is not None:
            planned[probe.joint] = probe

        # for cut() and waited(): the planned joints' previous reads (a read cut is still due)
        self._before = {j: self._last_read[j] for j in planned}
        for j in planned:
            self._last_read[j] = tick
        reads = tuple(planned.values())
        estimated = self.write_s + sum(timing.timeout_s if r.reprobe else timing.read_s(r.kind) for r in reads)
        return TickPlan(tick, reads, estimated, deferred, must)

    def cut(self, joints: Collection[int]) -> None:
        """A timeout made the bus late and the latest plan's reads of `joints` were left out: they
        count as not read, so they come first next time."""
        for j in joints:
            self._last_read[j] = self._before.get(j, -math.inf)

    def waited(self, joint: int, tick: int) -> float:
        """Ticks since `joint` (one of the latest plan's) was last planned before that plan."""
        return tick - self._before.get(joint, self._last_read.get(joint, -math.inf))


def worst_case_cycle_s(schedule: BusSchedule, swinging: Collection[int]) -> float:
    """Bus time of a tick in which every joint of `swinging` and one health read are due."""
    t = schedule.timing
    n = sum(len(schedule.legs.get(leg, ())) for leg in swinging)
    return schedule.write_s + n * t.read_s(POSITION) + t.read_s(HEALTH)
