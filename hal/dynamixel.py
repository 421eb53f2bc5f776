"""Protocol 1.0 driver for a chain of AX-12A servos on the ROBOTIS dynamixel-sdk.

Reads are individual READ round trips (the AX-12 has no sync/bulk read); goals go out in one
broadcast SYNC_WRITE. On top of the SDK it adds what a 10 ms control tick needs: packet
timeouts of a few ms (`hal.dynamixel_port`), every reply re-checked so a bad one is a flagged
sample, never an exception (`hal.dynamixel_reply`), lost servos re-probed only now and then, a
start-up self-check (`hal.self_check`) and recovery helpers. Single-threaded by design: one
DynamixelBus per port, used from one thread.

Details: docs/design/servo-bus.md ("The driver over the SDK").
"""
from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Iterable, Mapping

from hal.dynamixel_port import DEFAULT_LATENCY_TIMER_MS, DriverError, DynamixelPort, as_int
from hal.dynamixel_reply import Comm, Reply, classify_reply
from hal.protocol1 import MAX_ID, ErrorBit, decode_error, wire_time_model
from hal.self_check import SelfCheckReport, ServoReport, run_self_check

__all__ = [
    "Comm", "DriverError", "DynamixelBus", "RamSettings", "Reply", "SampleFlag", "SelfCheckReport",
    "ServoReport", "ServoSample", "classify_reply", "wire_time_model",
]


class SampleFlag(enum.IntFlag):
    OK = 0x01  # fresh, valid data this tick
    TIMEOUT = 0x02
    CORRUPT = 0x04  # a reply came, but it was not a valid status for the request
    SERVO_ERROR = 0x08  # the status carried error bits (see ServoSample.error)
    LOST = 0x10  # marked lost; not polled this tick (only re-probed now and then)


@dataclass(frozen=True)
class ServoSample:
    id: int
    flags: SampleFlag
    age: int | None  # ticks since the last good read (0 = this tick; None = never read)
    position: int | None = None  # last good values, ticks / control-table units
    speed: int | None = None
    load: int | None = None
    voltage: int | None = None  # 0.1 V
    temperature: int | None = None  # degC
    error: int = 0  # error byte of this tick's status (0 if none)

    @property
    def ok(self) -> bool:
        return bool(self.flags & SampleFlag.OK)

    @property
    def errors(self) -> tuple[str, ...]:
        return decode_error(self.error)


@dataclass
class _Health:
    timeouts: int = 0  # consecutive
    lost: bool = False
    lost_at: int = 0  # tick it was marked lost
    last_good: int | None = None
    values: tuple[int | None, ...] = (None,) * 5


@dataclass(frozen=True)
class RamSettings:
    """RAM configuration the daemon wants; lost at every power-up (re-apply after a brown-out)."""

    cw_compliance_margin: int = 1
    ccw_compliance_margin: int = 1
    cw_compliance_slope: int = 32
    ccw_compliance_slope: int = 32
    moving_speed: int = 0
    torque_limit: int = 1023
    punch: int = 32

    def blocks(self) -> list[tuple[int, bytes]]:
        """(address, bytes) of contiguous writes; torque enable is handled separately."""
        le = lambda v: v.to_bytes(2, "little")  # noqa: E731
        return [
            (26, bytes((self.cw_compliance_margin, self.ccw_compliance_margin,
                        self.cw_compliance_slope, self.ccw_compliance_slope))),
            (32, le(self.moving_speed) + le(self.torque_limit)),
            (48, le(self.punch)),
        ]


# --------------------------------------------------------------------------------------------
# The driver


class DynamixelBus(DynamixelPort):
    """One serial port with a chain of AX-12A servos.

    port:              device path (/dev/ttyUSB0, or an emulator's pty)
    ids:               the servos polled by read_positions/read_states
    packet_timeout_ms: fixed part of the per-packet timeout; default 2 x latency_timer_ms + 1
                       (3 ms with a 1 ms FTDI latency timer): a missing servo costs ~3 ms of
                       the 10 ms tick, not 34 ms
    lost_after:        consecutive timeouts before a servo is marked lost
    reprobe_every:     ticks between re-probes of a lost servo
    """

    def __init__(self, port: str, ids: Iterable[int], *, baud: int = 1_000_000,
                 packet_timeout_ms: float | None = None, latency_timer_ms: float = DEFAULT_LATENCY_TIMER_MS,
                 lost_after: int = 3, reprobe_every: int = 50, ram: RamSettings | None = None):
        self.ids = tuple(ids)
        for i in self.ids:
            if not isinstance(i, int) or not 0 <= i <= MAX_ID:
                raise ValueError(f"servo ID must be an integer 0..{MAX_ID}, got {i!r}")
        if len(set(self.ids)) != len(self.ids):
            raise ValueError(f"servo IDs listed twice: {self.ids}")
        if lost_after < 1 or reprobe_every < 1:
            raise ValueError("lost_after and reprobe_every must be >= 1")
        super().__init__(port, baud=baud, packet_timeout_ms=packet_timeout_ms, latency_timer_ms=latency_timer_ms)
        self.lost_after = lost_after
        self.reprobe_every = reprobe_every
        self.ram = ram or RamSettings()
        self.torque_enabled = False  # what we last commanded
        self.tick = 0
        self._health = {i: _Health() for i in self.ids}

    # ---- the control-loop calls ------------------------------------------------------------

    def read_positions(self) -> dict[int, ServoSample]:
        """One tick: Present Position (2 bytes @36) of every servo."""
        return self._poll(2)

    def read_states(self) -> dict[int, ServoSample]:
        """One tick: position, speed, load, voltage, temperature (8 bytes @36) of every servo."""
        return self._poll(8)

    def write_goals(self, goals: Mapping[int, int]) -> Reply:
        """Goal Position ticks (0..1023) for many servos in one SYNC_WRITE."""
        values = {}
        for servo_id, ticks in goals.items():
            t = as_int(ticks)  # numpy integers welcome, floats are a caller's bug
            if t is None or not 0 <= t <= 1023:
                raise ValueError(f"goal for servo {servo_id} must be integer ticks 0..1023, got {ticks!r}")
            values[servo_id] = (t & 0xFF, t >> 8)
        return self.sync_write(30, 2, values)

    def set_torque(self, enabled: bool, ids: Iterable[int] | None = None, *, verify: bool = False) -> list[int]:
        """Torque on/off by one SYNC_WRITE; with verify, the IDs that did not take it."""
        ids = tuple(self.ids if ids is None else ids)
        self.sync_write(24, 1, {i: (1 if enabled else 0,) for i in ids})
        self.torque_enabled = enabled
        if not verify:
            return []
        bad = []
        for i in ids:
            r = self.read(i, 24, 1)
            if r.comm is not Comm.OK or not r.data or r.data[0] != (1 if enabled else 0):
                bad.append(i)
        return bad

    def health(self, servo_id: int) -> tuple[bool, int]:
        """(lost, consecutive timeouts) of a polled servo."""
        h = self._health[servo_id]
        return h.lost, h.timeouts

    @property
    def lost_ids(self) -> tuple[int, ...]:
        return tuple(i for i, h in self._health.items() if h.lost)

    def _poll(self, length: int) -> dict[int, ServoSample]:
        self.tick += 1
        return {i: self._sample(i, length) for i in self.ids}

    def _sample(self, servo_id: int, length: int) -> ServoSample:
        h = self._health[servo_id]
        if h.lost and (self.tick - h.lost_at) % self.reprobe_every:
            return self._stale(servo_id, h, SampleFlag.LOST, 0)
        reply = self.read(servo_id, 36, length)
        if reply.comm is Comm.TIMEOUT:
            h.timeouts += 1
            if not h.lost and h.timeouts >= self.lost_after:
                h.lost, h.lost_at = True, self.tick
            return self._stale(servo_id, h, SampleFlag.TIMEOUT | (SampleFlag.LOST if h.lost else 0), 0)
        h.timeouts, h.lost = 0, False  # it answered: whatever it said, it is there
        if reply.comm is not Comm.OK:
            return self._stale(servo_id, h, SampleFlag.CORRUPT, 0)
        flags = SampleFlag.SERVO_ERROR if reply.error else SampleFlag(0)
        if not reply.data:  # the servo refused the READ
            return self._stale(servo_id, h, flags, reply.error)
        d = reply.data
        values = (d[0] | d[1] << 8,) + ((d[2] | d[3] << 8, d[4] | d[5] << 8, d[6], d[7]) if length >= 8 else h.values[1:])
        h.values, h.last_good = values, self.tick
        return ServoSample(servo_id, flags | SampleFlag.OK, 0, *values, error=reply.error)

    def _stale(self, servo_id: int, h: _Health, flags: SampleFlag, error: int) -> ServoSample:
        age = None if h.last_good is None else self.tick - h.last_good
        return ServoSample(servo_id, flags, age, *h.values, error=error)

    # ---- recovery --------------------------------------------------------------------------

    def recover_shutdown(self, ids: Iterable[int] | None = None, torque_limit: int | None = None) -> dict[int, Reply]:
        """Rewrite Torque Limit on servos an alarm shut down (limit 0, or overload/overheat set).

        The AX-12 zeroes Torque Limit on an alarm in its Shutdown mask and stays limp until the
        host writes a non-zero limit (reference §6). Returns the write replies by ID.
        """
        value = self.ram.torque_limit if torque_limit is None else torque_limit
        if not 1 <= value <= 1023:
            raise ValueError(f"torque limit must be 1..1023, got {value}")
        done = {}
        for i in (self.ids if ids is None else ids):
            r = self.read(i, 34, 2)
            if r.comm is not Comm.OK or len(r.data) != 2:
                continue
            if (r.data[0] | r.data[1] << 8) == 0 or r.error & (ErrorBit.OVERLOAD | ErrorBit.OVERHEAT):
                done[i] = self.write(i, 34, value.to_bytes(2, "little"))
        return done

    def check_ram(self, ids: Iterable[int] | None = None) -> list[int]:
        """IDs whose RAM no longer holds what we set (a brown-out resets RAM, torque off)."""
        stale = []
        for i in (self.ids if ids is None else ids):
            r = self.read(i, 24, 26)  # 24..49: the whole RAM area
            if r.comm is not Comm.OK or len(r.data) != 26:
                continue
            ram = bytes(24) + r.data
            wanted = {a: d for a, d in self.ram.blocks()}
            if any(ram[a:a + len(d)] != d for a, d in wanted.items()) or ram[24] != int(self.torque_enabled):
                stale.append(i)
        return stale

    def reapply_ram(self, ids: Iterable[int] | None = None) -> list[int]:
        """Write the RAM settings (then torque, as last commanded) again; IDs that refused."""
        ids = tuple(self.ids if ids is None else ids)
        for address, data in self.ram.blocks():
            self.sync_write(address, len(data), {i: data for i in ids})
        if self.torque_enabled:
            # the servo took Goal := Present at power-up, so torque on holds it where it is
            self.sync_write(24, 1, {i: (1,) for i in ids})
        return self.check_ram(ids)

    def configure_ram(self, settings: RamSettings | None = None) -> list[int]:
        if settings is not None:
            self.ram = settings
        return self.reapply_ram()

    # ---- start-up self-check ---------------------------------------------------------------

    def self_check(self, expected_ids: Iterable[int] | None = None, *, fix_return_delay: bool = False,
                   angle_limits: Mapping[int, tuple[int, int]] | None = None,
                   min_voltage: float = 9.0, max_voltage: float = 12.6,
                   duplicate_window_s: float = 0.003, position_probes: int = 3) -> SelfCheckReport:
        """Check the chain before torque on; returns a report (see SelfCheckReport.format). What
        it checks, and what fix_return_delay writes: `hal.self_check.run_self_check`."""
        return run_self_check(self, expected_ids, fix_return_delay=fix_return_delay, angle_limits=angle_limits,
                              min_voltage=min_voltage, max_voltage=max_voltage,
                              duplicate_window_s=duplicate_window_s, position_probes=position_probes)
