"""When the daemon may tell systemd "I am alive": the pure health rule behind WATCHDOG=1.

A free-running ping would keep a wedged robot controller "alive" forever, so the ping is tied
to the control loop: each check compares the loop now with the loop at the previous check, and
the loop is healthy when its heartbeat is fresh, there is no overrun storm and the bus is not
stale. While unhealthy no ping goes out, so systemd restarts the daemon once WatchdogSec
passes without one; a short hiccup costs one skipped ping and nothing else.

The rule's three conditions: docs/design/daemon.md ("The systemd watchdog's health rule").
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from scarabd.telemetry import TickFrame

TICK_S = 0.01


@dataclass(frozen=True)
class WatchdogPolicy:
    heartbeat_timeout_s: float = 0.25
    overrun_storm_fraction: float = 0.5
    stale_bus_s: float = 1.0


@dataclass(frozen=True)
class LoopSample:
    """What the check reads off the control loop (plain numbers, read without locks)."""

    now_ns: int
    heartbeat_ns: int  # monotonic time the last tick finished (0 = none yet)
    ticks: int  # ticks run so far
    skipped: int  # deadlines skipped so far
    freshest_age_ticks: int | None  # min over joints of ticks since a good read; None = unknown


def loop_sample(loop, frame: TickFrame | None, now_ns: int) -> LoopSample:
    """Read a LoopSample from a scarabd.loop.ControlLoop and its latest TickFrame (or None)."""
    age = frame.age if frame is not None else None
    return LoopSample(now_ns, loop.heartbeat_ns, loop.tick, loop.stats.skipped,
                      min(age) if age else None)


def assess(prev: LoopSample | None, cur: LoopSample, policy: WatchdogPolicy = WatchdogPolicy()) -> str | None:
    """None when healthy, else the reason in a few words (for STATUS= and the log)."""
    if cur.heartbeat_ns <= 0:
        return "control loop has not ticked"
    silent_s = (cur.now_ns - cur.heartbeat_ns) / 1e9
    if silent_s > policy.heartbeat_timeout_s:
        return f"control loop silent for {silent_s:.2f} s"
    if prev is not None:
        ran, skipped = cur.ticks - prev.ticks, cur.skipped - prev.skipped
        if skipped > 0 and skipped > policy.overrun_storm_fraction * (ran + skipped):
            return f"overrun storm: {skipped} of {ran + skipped} deadlines skipped"
    age = cur.freshest_age_ticks
    if age is not None and age * TICK_S > policy.stale_bus_s:
        return f"servo bus stale: no servo read for {age * TICK_S:.2f} s"
    return None


class WatchdogState:
    """Remembers the previous sample and the last verdict; says which transitions to report."""

    def __init__(self, policy: WatchdogPolicy = WatchdogPolicy()):
        self.policy = policy
        self.prev: LoopSample | None = None
        self.reason: str | None = None  # the current problem, None while healthy
        self.checks = 0
        self.pings_withheld = 0

    def check(self, sample: LoopSample) -> tuple[bool, bool]:
        """-> (ping now, healthy/unhealthy flipped since the last check; the first check
        counts as healthy before it)."""
        reason = assess(self.prev, sample, self.policy)
        self.prev = sample
        changed = (reason is None) != (self.reason is None)
        self.reason = reason
        self.checks += 1
        if reason is not None:
            self.pings_withheld += 1
        return reason is None, changed


def ping_period_s(interval_s: float) -> float:
    """sd_watchdog_enabled(3): keep-alive at half the interval."""
    return interval_s / 2
