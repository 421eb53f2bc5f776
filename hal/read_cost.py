"""What an answered read really takes on one bus: the cost the tick's clock decides with.

Per read kind, a smoothed mean and mean deviation of answered reads (TCP's SRTT/RTTVAR,
RFC 6298), starting at the timing model: a slower adapter or a loaded host makes the plan's
estimate too short. Two questions are answered from it: may a read still start before the
tick's limit, and does a silence cut short by the limit say anything about the servo.
Why these gains and K values: docs/design/servo-bus.md.
"""
from __future__ import annotations

from hal.bus_schedule import HEALTH, POSITION, BusTiming, ReadKind

__all__ = ["READ_COST_GAIN", "READ_DEV_GAIN", "READ_DEV_K", "RTO_DEV_K", "ReadCost"]

READ_COST_GAIN = 0.1  # weight of the newest answered read in the bus's measured read cost
READ_DEV_GAIN = 0.25  # ... and in its mean deviation (RFC 6298's RTTVAR gain)
RTO_DEV_K = 4.0  # a silence that long after the request is evidence (see ReadCost.proves_nothing)
READ_DEV_K = 1.0  # a read starts only if its usual cost + K deviations is left before the limit


class ReadCost:
    """The measured cost of answered reads on one bus, per kind.

    timing:           the schedule's cost model (the starting estimate, and its timeout)
    packet_timeout_s: the driver's packet timeout: no read waits longer
    """

    def __init__(self, timing: BusTiming, packet_timeout_s: float):
        self.timing = timing
        self.packet_timeout_s = packet_timeout_s
        self.read_s = {kind: timing.read_s(kind) for kind in (POSITION, HEALTH)}
        self.read_dev = {kind: 0.25 * v for kind, v in self.read_s.items()}

    def answer_s(self, kind: ReadKind, k_dev: float) -> float:
        """How long an answer to a read of `kind` takes on this bus: measured cost + k_dev
        measured deviations."""
        return self.read_s[kind] + k_dev * self.read_dev[kind]

    def start_needs_s(self, kind: ReadKind) -> float:
        """Time that must be left before the tick's limit for a read of `kind` to start."""
        return min(self.answer_s(kind, READ_DEV_K), self.packet_timeout_s)

    def proves_nothing(self, kind: ReadKind, cap_s: float | None) -> bool:
        """A read whose wait was capped at cap_s proves nothing by its silence: the cap is below
        this bus's answer time + RTO_DEV_K deviations (TCP's retransmission timeout), or the
        timing's timeout if that is shorter. Stance reads late in a tick are cut shorter than the
        full timeout as a rule, so only silences past that count towards "lost"."""
        return cap_s is not None and cap_s < min(self.timing.timeout_s, self.answer_s(kind, RTO_DEV_K))

    def learn(self, kind: ReadKind, took_s: float, limit_s: float) -> None:
        """Take in an answered read that took took_s, bounded by the packet timeout and the
        tick's limit: one read across a host stall must not make the next ones look
        unaffordable for long."""
        took = min(took_s, self.packet_timeout_s, limit_s)
        err = took - self.read_s[kind]
        self.read_s[kind] += READ_COST_GAIN * err
        self.read_dev[kind] += READ_DEV_GAIN * (abs(err) - self.read_dev[kind])
