"""The start-up self-check of a servo chain, before torque on, and its report.

Pings every expected ID and the factory ID 1, reads each answering servo's whole control
table and judges it: IDs, duplicates, a servo reset to ID 1, model, Return Delay, angle limits,
Status Return Level, voltage, alarms. Runs on a `DynamixelBus` (`DynamixelBus.self_check`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Iterable, Mapping

import serial

from hal import control_table as ct
from hal.dynamixel_reply import Comm, Reply
from hal.protocol1 import Direction, ErrorBit, Packet, StreamParser, decode_error

if TYPE_CHECKING:
    from hal.dynamixel import DynamixelBus

__all__ = ["EEPROM_SETTLE_S", "SelfCheckReport", "ServoReport", "run_self_check"]

EEPROM_SETTLE_S = 0.010  # an AX-12 is deaf ~6 ms per EEPROM byte written
_ALARM_BITS = ErrorBit.OVERLOAD | ErrorBit.OVERHEAT | ErrorBit.VOLTAGE


@dataclass
class ServoReport:
    id: int
    answered: bool = False
    model_number: int | None = None
    firmware_version: int | None = None
    return_delay_us: int | None = None
    cw_angle_limit: int | None = None
    ccw_angle_limit: int | None = None
    status_return_level: int | None = None
    voltage: float | None = None  # V
    temperature: int | None = None
    torque_enabled: bool | None = None
    torque_limit: int | None = None
    locked: bool | None = None
    error: int = 0
    duplicate: bool = False
    corrupt_replies: int = 0
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    fixed: list[str] = field(default_factory=list)


@dataclass
class SelfCheckReport:
    expected: tuple[int, ...]
    servos: dict[int, ServoReport]
    missing: tuple[int, ...]
    unexpected: tuple[int, ...]
    duplicates: tuple[int, ...]
    problems: list[str] = field(default_factory=list)  # bus-level
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Safe to enable torque: every expected servo present, unique and sane."""
        return not self.problems and not any(s.problems for s in self.servos.values())

    def format(self) -> str:
        lines = [f"servo bus self-check: {'OK' if self.ok else 'PROBLEMS'} "
                 f"({len(self.expected) - len(self.missing)}/{len(self.expected)} expected servos answer)"]
        lines += [f"  problem: {p}" for p in self.problems]
        lines += [f"  warning: {w}" for w in self.warnings]
        for sid in sorted(self.servos):
            s = self.servos[sid]
            if not s.answered:
                lines.append(f"  ID {sid:3d}: no answer")
                continue
            if s.model_number is None:
                lines.append(f"  ID {sid:3d}: answers PING; control table not read")
                lines += [f"          problem: {p}" for p in s.problems]
                continue
            volts = f"{s.voltage:.1f} V" if s.voltage is not None else "? V"
            rdt = f"{s.return_delay_us} us" if s.return_delay_us is not None else "?"
            limits = f"{s.cw_angle_limit}..{s.ccw_angle_limit}"
            lines.append(f"  ID {sid:3d}: model {s.model_number} fw {s.firmware_version}, {volts}, "
                         f"return delay {rdt}, limits {limits}, SRL {s.status_return_level}"
                         + (f", errors {'+'.join(decode_error(s.error))}" if s.error else ""))
            lines += [f"          problem: {p}" for p in s.problems]
            lines += [f"          warning: {w}" for w in s.warnings]
            lines += [f"          fixed: {f}" for f in s.fixed]
        return "\n".join(lines)



def run_self_check(bus: "DynamixelBus", expected_ids: Iterable[int] | None = None, *,
                   fix_return_delay: bool = False, angle_limits: Mapping[int, tuple[int, int]] | None = None,
                   min_voltage: float = 9.0, max_voltage: float = 12.6,
                   duplicate_window_s: float = 0.003, position_probes: int = 3) -> SelfCheckReport:
    """Check the chain before torque on; returns a report (see SelfCheckReport.format).

    Pings every expected ID and the factory ID 1; reads each answering servo's whole
    control table; listens after each PING for a second status with the same ID (two
    servos at different Return Delays) and reads Present Position a few times to catch two
    servos with the same Return Delay garbling each other. With fix_return_delay, writes
    Return Delay 0 to servos that have another value (EEPROM; once, at commissioning).
    """
    expected = tuple(bus.ids if expected_ids is None else expected_ids)
    probe = list(expected) + ([1] if 1 not in expected else [])
    servos: dict[int, ServoReport] = {}
    for sid in probe:
        rep = ServoReport(sid)
        reply = bus.ping(sid)
        if reply.comm is Comm.TIMEOUT:
            reply = bus.ping(sid)  # one retry: a single lost reply is not a missing servo
        rep.answered = reply.comm in (Comm.OK, Comm.CORRUPT)
        if reply.comm is Comm.CORRUPT:
            rep.corrupt_replies += 1
        if rep.answered:
            rep.duplicate = _extra_status(bus, sid, duplicate_window_s)
        if rep.answered or sid in expected:
            servos[sid] = rep
        if rep.answered:
            _inspect(bus, rep, fix_return_delay, angle_limits, min_voltage, max_voltage,
                     duplicate_window_s, position_probes)
    missing = tuple(i for i in expected if not servos[i].answered)
    unexpected = tuple(i for i, s in servos.items() if s.answered and i not in expected)
    duplicates = tuple(i for i, s in servos.items() if s.duplicate)
    report = SelfCheckReport(expected, servos, missing, unexpected, duplicates)
    if missing:
        report.problems.append(f"no answer from ID(s) {', '.join(map(str, missing))}")
    for i in duplicates:
        report.problems.append(f"more than one servo answers to ID {i}")
    factory = servos.get(1)
    if factory is not None and factory.answered and (1 in unexpected or factory.duplicate):
        hint = f" (probably ID {missing[0]})" if len(missing) == 1 else ""
        report.problems.append(f"a servo sits at the factory ID 1{hint}: it was reset; give it its ID "
                               "back with only that servo connected")
    for i in unexpected:
        if i != 1:
            report.warnings.append(f"ID {i} answers but is not expected")
    return report


def _extra_status(bus: "DynamixelBus", servo_id: int, window_s: float) -> bool:
    """Listen a moment after a reply: a second status with the same ID means a duplicate."""
    time.sleep(window_s)
    try:
        data = bus.read_pending()
    except (serial.SerialException, OSError):
        return False
    return any(isinstance(p, Packet) and p.id == servo_id
               for p in StreamParser(Direction.STATUS).feed(data))


def _read_retry(bus: "DynamixelBus", servo_id: int, address: int, length: int, rep: ServoReport,
                tries: int = 3) -> Reply:
    reply = Reply(Comm.TIMEOUT)
    for _ in range(tries):
        reply = bus.read(servo_id, address, length)
        if reply.comm is Comm.OK:
            break
        if reply.comm is Comm.CORRUPT:
            rep.corrupt_replies += 1
    return reply


def _inspect(bus: "DynamixelBus", rep: ServoReport, fix_return_delay: bool, angle_limits, min_v: float,
             max_v: float, window_s: float, position_probes: int) -> None:
    sid = rep.id
    table = _read_retry(bus, sid, 0, ct.TABLE_SIZE, rep)
    if table.comm is not Comm.OK or len(table.data) != ct.TABLE_SIZE:
        if table.comm is Comm.TIMEOUT and not rep.corrupt_replies:
            rep.problems.append("answers PING but not READ (Status Return Level 0?)")
        elif rep.corrupt_replies:
            rep.problems.append(f"control table unreadable, {rep.corrupt_replies} corrupt replies: "
                                "a noisy line, or two servos with this ID answering at once")
        else:
            rep.problems.append(f"control table unreadable: {table.detail or table.comm.value}")
        return
    t = table.data
    g = lambda name: ct.get(t, name)  # noqa: E731
    rep.model_number, rep.firmware_version = g("model_number"), g("firmware_version")
    rep.return_delay_us = 2 * g("return_delay_time")
    rep.cw_angle_limit, rep.ccw_angle_limit = g("cw_angle_limit"), g("ccw_angle_limit")
    rep.status_return_level = g("status_return_level")
    rep.voltage, rep.temperature = g("present_voltage") / 10.0, g("present_temperature")
    rep.torque_enabled, rep.torque_limit = bool(g("torque_enable")), g("torque_limit")
    rep.locked, rep.error = bool(g("lock")), table.error
    bus.note_status_return_level(sid, rep.status_return_level)
    if window_s > 0 and not rep.duplicate:
        rep.duplicate = _extra_status(bus, sid, window_s)
    for _ in range(position_probes):
        _read_retry(bus, sid, 36, 2, rep, tries=1)
    if rep.corrupt_replies and not rep.duplicate:
        rep.warnings.append(f"{rep.corrupt_replies} corrupt replies: a noisy line, or two servos "
                            "with this ID answering at once")
    _judge(bus, rep, table.error, fix_return_delay, angle_limits, min_v, max_v)


def _judge(bus: "DynamixelBus", rep: ServoReport, error: int, fix_return_delay: bool, angle_limits,
           min_v: float, max_v: float) -> None:
    """A read servo's problems (not fit to start) and warnings; error: its status error byte.
    With fix_return_delay, Return Delay 0 is written (EEPROM) where it is not."""
    sid = rep.id
    if rep.model_number != ct.MODEL_NUMBER_AX12:
        rep.problems.append(f"model number {rep.model_number}, not an AX-12 ({ct.MODEL_NUMBER_AX12})")
    if rep.return_delay_us:
        if fix_return_delay and not rep.locked:
            w = bus.write(sid, 5, (0,))
            time.sleep(EEPROM_SETTLE_S)
            after = bus.read(sid, 5, 1)
            if w.ok and after.comm is Comm.OK and after.data == b"\x00":
                rep.fixed.append(f"return delay {rep.return_delay_us} us -> 0")
                rep.return_delay_us = 0
            else:
                rep.warnings.append(f"could not set return delay to 0 ({w.detail or w.errors})")
        else:
            rep.warnings.append(f"return delay {rep.return_delay_us} us: set it to 0 "
                                "(self_check(fix_return_delay=True)) for ~3x the read rate")
    if rep.cw_angle_limit == 0 and rep.ccw_angle_limit == 0:
        rep.problems.append("wheel mode (both angle limits 0): a joint servo needs limits")
    if angle_limits and sid in angle_limits and (rep.cw_angle_limit, rep.ccw_angle_limit) != tuple(angle_limits[sid]):
        lo, hi = angle_limits[sid]
        rep.warnings.append(f"angle limits {rep.cw_angle_limit}..{rep.ccw_angle_limit}, configured {lo}..{hi}")
    if rep.status_return_level == 0:
        rep.problems.append("status return level 0: reads are impossible")
    elif rep.status_return_level == 1:
        rep.warnings.append("status return level 1: writes are sent without waiting for a status")
    if error & ErrorBit.VOLTAGE or not min_v <= rep.voltage <= max_v:
        msg = f"supply {rep.voltage:.1f} V outside {min_v:.1f}..{max_v:.1f} V"
        (rep.problems if error & ErrorBit.VOLTAGE else rep.warnings).append(msg)
    if error & (ErrorBit.OVERLOAD | ErrorBit.OVERHEAT):
        rep.problems.append(f"alarm: {'+'.join(decode_error(error & _ALARM_BITS))}")
    if rep.torque_limit == 0:
        rep.problems.append("torque limit 0 (alarm shutdown): recover_shutdown() rewrites it")
    if rep.torque_enabled:
        rep.warnings.append("torque already enabled")
