"""One servo as the HAL knows it: its last good values and how its latest reads went (pure
bookkeeping, updated on its bus thread from each reply)."""
from __future__ import annotations

import enum
from dataclasses import dataclass

from hal.bus_schedule import POSITION, ReadKind
from hal.dynamixel import Comm, RamSettings, Reply

__all__ = ["Outcome", "ServoTrack"]


class Outcome(enum.Enum):
    OK = "ok"
    TIMEOUT = "timeout"
    CORRUPT = "corrupt"
    REFUSED = "refused"
    FAILED = "failed"


@dataclass
class ServoTrack:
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
        wait below what a present servo needs (`ReadCost.proves_nothing`), so its silence says
        nothing about the servo and does not count towards lost."""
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
