"""Recovery from AX-12 alarm shutdowns, without stopping the bus.

An alarm in the Shutdown mask (overload, overheat) makes the servo zero its Torque Limit and go
limp until the host writes a non-zero limit. Every status carries the alarm bits and a health
read also shows the zeroed limit, so a shutdown is seen from any read. After
`RecoveryPolicy.cooldown_s`, and for overheat once the servo is below `resume_below_c`, the
Torque Limit is written again, at most `max_attempts` times per servo.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

from hal.dynamixel import RamSettings
from hal.protocol1 import ErrorBit
from hal.servo_track import ServoTrack

__all__ = ["SHUTDOWN_MASK", "RecoveryPolicy", "mark_recovered", "ready_to_recover", "shutdown_seen", "torque_limit_writes"]

SHUTDOWN_MASK = int(ErrorBit.OVERHEAT | ErrorBit.OVERLOAD)  # factory Alarm Shutdown (18) = 0x24


@dataclass(frozen=True)
class RecoveryPolicy:
    cooldown_s: float = 5.0  # after an alarm shutdown, before the Torque Limit is rewritten
    resume_below_c: float = 65.0  # overheat: and not before the servo is this cool
    max_attempts: int = 5  # automatic recoveries per servo; then it stays off (health shows it)
    reapply_interval_s: float = 0.5  # at most one RAM re-send per this interval (brown-out)


def shutdown_seen(t: ServoTrack, now: float, health: bool) -> bool:
    """Update t's shutdown state from its latest status (health: it was a good health read).
    True when this read shows a shutdown not seen before."""
    alarm = bool(t.error & SHUTDOWN_MASK) or (health and t.torque_limit == 0)
    if alarm and t.shutdown_since is None:
        t.shutdown_since = now
        return True
    if not alarm and health and t.torque_limit:
        t.shutdown_since = None  # healthy again (recovered, or power-cycled)
    return False


def ready_to_recover(tracks: Iterable[ServoTrack], policy: RecoveryPolicy, now: float,
                     urgent: set[int]) -> list[ServoTrack]:
    """Servos whose shutdown has cooled down long enough for the Torque Limit rewrite. One
    cooled down but without a health read since joins `urgent` (a fresh temperature first)."""
    ready = []
    for t in tracks:
        if t.shutdown_since is None or t.lost or t.recoveries >= policy.max_attempts:
            continue
        cooled_at = t.shutdown_since + policy.cooldown_s
        if now < cooled_at:
            continue
        if t.health_at is None or t.health_at < cooled_at:
            urgent.add(t.joint)
            continue
        if t.temperature is not None and t.temperature >= policy.resume_below_c:
            continue
        ready.append(t)
    return ready


def torque_limit_writes(ready: Iterable[ServoTrack], ram: RamSettings) -> dict[int, bytes]:
    """The Torque Limit (register 34, 2 bytes) each recovering servo gets, by servo ID."""
    return {t.servo_id: t.torque_limit_ticks(ram).to_bytes(2, "little") for t in ready}


def mark_recovered(ready: Iterable[ServoTrack]) -> None:
    """The Torque Limit rewrite went out: count it, and the servos are out of shutdown."""
    for t in ready:
        t.recoveries += 1
        t.shutdown_since = None
        t.error &= ~SHUTDOWN_MASK
