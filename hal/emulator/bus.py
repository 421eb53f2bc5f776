"""Byte-level emulation of a daisy chain of AX-12A servos speaking protocol 1.0.

Pure: `AX12Chain.feed(bytes) -> bytes` returns what the chain puts on the wire; there is no
I/O and no clock inside. Pass `now` (seconds, any epoch) to get timing: replies are then due at
`now + turnaround + transmission time` (and late replies later still), collected with `poll`;
timed fault events fire; EEPROM writes make a servo deaf for a while. Without `now` every
reply comes back at once and a "late" reply comes out with the next call instead.

Firmware behaviour follows shared/reference/dynamixel-ax12.md §1.4-1.5, §2 and §5. Choices
where the reference marks the real behaviour as unknown (†) are listed in UNDOCUMENTED.

The physical state of each servo (where it is, how hot, ...) comes from a `ServoBackend`; the
chain owns only the firmware: control table, error bits, status replies.
"""
from __future__ import annotations

import heapq
import itertools
import math
from collections import Counter
from dataclasses import dataclass
from typing import Iterable, Mapping, Protocol, Sequence

from hal import control_table as ct
from hal.emulator.faults import Fate, FaultEvent, FaultInjector, FaultSpec, FaultSpecError
from hal.protocol1 import (
    BROADCAST_ID,
    MAX_ID,
    Direction,
    ErrorBit,
    Instruction,
    Packet,
    Rejected,
    RejectReason,
    StreamParser,
    byte_time,
    encode_status,
)

UNDOCUMENTED = """\
- bad checksum: the addressed servo replies with the checksum bit, under the Status Return
  Level rule of the (possibly garbled) instruction byte; broadcast: no reply
- malformed parameters (READ without exactly 2, WRITE/REG_WRITE without data, SYNC_WRITE with a
  ragged body): instruction error; unknown instruction: instruction error
- READ of length 0 or past address 49: range error, no data
- write touching a read-only or reserved address, half a 16-bit register, or EEPROM while
  locked: range error; nothing of that packet is written
- goal position outside [CW, CCW] angle limit (joint mode): angle-limit error, not written
- Lock: cleared by a power cycle (brown-out) and by RESET; writing 0 while locked: range error
- RESET replies (SRL 2) with its old ID, then resets EEPROM and RAM (torque off)
- two servos with the same ID answering at overlapping times garble each other (bytewise AND,
  as on an open-collector-like line); at different Return Delays both replies arrive
- SYNC_WRITE: a servo listed twice applies its first entry
- a half-received packet is dropped after RX_GAP_TIMEOUT of silence (timed mode only), so a
  host that died mid-packet does not garble the first packet after it restarts
"""

FIRMWARE_LATENCY = 22e-6  # s, AX-12 READ turnaround with RDT 0 (reference §1.5)
EEPROM_WRITE_TIME = 0.006  # s per EEPROM byte written; the servo is deaf meanwhile
BAUD_TOLERANCE = 0.03  # a UART tolerates about 3 % baud mismatch
RX_GAP_TIMEOUT = 0.05  # s of silence after which a half-received packet is dropped
# The firmware checks its alarms at 1 kHz. Here an addressed servo is checked on every reply
# (all the host can observe) and the whole chain every ALARM_PERIOD, which keeps the pty loop cheap.
ALARM_PERIOD = 0.01  # s

# Registers the motor controller acts on: a write to any of them is forwarded to the backend.
_MOTION_REGISTERS = frozenset(
    ("torque_enable", "cw_compliance_margin", "ccw_compliance_margin", "cw_compliance_slope",
     "ccw_compliance_slope", "goal_position", "moving_speed", "torque_limit", "punch")
)
# plain ints: IntFlag arithmetic is slow enough to matter on the per-reply path
VOLTAGE, ANGLE_LIMIT, OVERHEAT, RANGE, CHECKSUM, OVERLOAD, INSTRUCTION = (int(b) for b in ErrorBit)
_STATE_BITS = VOLTAGE | OVERHEAT | OVERLOAD
_RAM_START = ct.EEPROM_END


# --------------------------------------------------------------------------------------------
# Backend protocol: the physics side of each servo, by chain index (0..n-1; IDs can change)


@dataclass(frozen=True)
class ServoState:
    """What the servo's sensors say, in control-table units."""

    position: int = 512  # ticks 0..1023
    speed: int = 0  # 0..2047, 0.111 rpm per unit, bit 10 = turning CW
    load: int = 0  # 0..2047, ~0.1 % of max output, bit 10 = CW
    voltage: int = 120  # 0.1 V
    temperature: int = 30  # degC
    moving: bool = False
    errors: int = 0  # ErrorBit mask the hardware raises itself (overheat, overload, voltage)


@dataclass(frozen=True)
class ServoCommand:
    """What the firmware asks the motor controller to do (the RAM registers that matter)."""

    torque_enable: bool
    goal_position: int
    moving_speed: int  # 0 = no speed control (max)
    torque_limit: int  # 0..1023; 0 after an alarm shutdown
    cw_compliance_margin: int
    ccw_compliance_margin: int
    cw_compliance_slope: int
    ccw_compliance_slope: int
    punch: int


class ServoBackend(Protocol):
    """The physical servos behind the emulated firmware.

    `state(i)` is called whenever the firmware needs a sensor value (every status reply, every
    READ of the present-value registers); `command(i, cmd)` whenever a motion register changes,
    at start-up, after a reset and after a brown-out. Both take the chain index, not the ID.
    Time is the backend's business (see FollowerBackend.advance).
    """

    def state(self, index: int) -> ServoState: ...

    def command(self, index: int, command: ServoCommand) -> None: ...


# AX-12 speed unit and the fastest the motor can go (59 rpm at 12 V, reference §2.2)
_TICKS_PER_S_PER_SPEED_UNIT = (0.111 * 360.0 / 60.0) / (300.0 / 1023.0)
_MAX_SPEED_UNITS = 531


class FollowerBackend:
    """A first-order position follower per servo, for tests and the stand-alone emulator.

    With torque on and a non-zero torque limit the position approaches the goal with time
    constant `tau`, no faster than Moving Speed (0 = the motor's 59 rpm). Nothing moves until
    `advance(dt)` is called. Voltage, temperature and hardware error bits are settable.
    """

    def __init__(self, n: int, position: int | Sequence[int] = 512, tau: float = 0.03,
                 voltage: int = 120, temperature: int = 30):
        positions = [position] * n if isinstance(position, int) else list(position)
        if len(positions) != n:
            raise ValueError(f"{len(positions)} initial positions for {n} servos")
        self.tau = tau
        self._pos = [float(p) for p in positions]
        self._speed = [0.0] * n  # ticks/s, signed
        self._cmd: list[ServoCommand | None] = [None] * n
        self._voltage = [voltage] * n
        self._temperature = [temperature] * n
        self._errors = [0] * n

    def state(self, index: int) -> ServoState:
        pos = min(1023, max(0, round(self._pos[index])))
        v = self._speed[index]
        speed = min(1023, round(abs(v) / _TICKS_PER_S_PER_SPEED_UNIT)) | (0x400 if v < 0 else 0)
        cmd = self._cmd[index]
        load, moving = 0, False
        if cmd is not None and cmd.torque_enable:
            err = cmd.goal_position - self._pos[index]
            margin = cmd.cw_compliance_margin if err < 0 else cmd.ccw_compliance_margin
            slope = max(1, cmd.cw_compliance_slope if err < 0 else cmd.ccw_compliance_slope)
            drive = 0.0 if abs(err) <= margin else min(1.0, (abs(err) - margin) / slope)
            load = min(1023, round(drive * cmd.torque_limit))
            load |= 0x400 if err < 0 and load else 0  # bit 10: pushing CW
            moving = abs(err) > margin or abs(v) > 1.0
        return ServoState(pos, speed, load, self._voltage[index], self._temperature[index], moving,
                          self._errors[index])

    def command(self, index: int, command: ServoCommand) -> None:
        self._cmd[index] = command

    def advance(self, dt: float) -> None:
        if dt <= 0:
            return
        alpha = 1.0 - math.exp(-dt / self.tau)
        for i, cmd in enumerate(self._cmd):
            if cmd is None or not cmd.torque_enable or cmd.torque_limit == 0:
                self._speed[i] = 0.0
                continue
            units = cmd.moving_speed & 0x3FF
            vmax = _TICKS_PER_S_PER_SPEED_UNIT * (min(units, _MAX_SPEED_UNITS) if units else _MAX_SPEED_UNITS)
            step = (cmd.goal_position - self._pos[i]) * alpha
            step = max(-vmax * dt, min(vmax * dt, step))
            self._pos[i] = min(1023.0, max(0.0, self._pos[i] + step))
            self._speed[i] = step / dt

    # test hooks
    def set_position(self, index: int, ticks: float) -> None:
        self._pos[index] = float(ticks)

    def set_voltage(self, index: int, decivolts: int) -> None:
        self._voltage[index] = decivolts

    def set_temperature(self, index: int, celsius: int) -> None:
        self._temperature[index] = celsius

    def set_errors(self, index: int, bits: int) -> None:
        self._errors[index] = bits


# --------------------------------------------------------------------------------------------
# One servo's firmware state


class EmulatedServo:
    """Control table and firmware state of one AX-12A in the chain."""

    def __init__(self, index: int, table: bytearray):
        self.index = index
        self.table = table
        self.registered: tuple[int, bytes] | None = None  # pending REG_WRITE (address, data)
        self.latched = 0  # injected error bits, cleared by a non-zero Torque Limit write
        self.missing = False  # unplugged: neither executes nor answers
        self.deaf_until = -math.inf  # busy writing EEPROM

    @property
    def id(self) -> int:
        return self.table[3]

    def get(self, name: str) -> int:
        return ct.get(self.table, name)

    def set(self, name: str, value: int) -> None:
        """Poke a register directly (test set-up), bypassing every firmware check."""
        ct.put(self.table, name, value)

    @property
    def locked(self) -> bool:
        return self.table[47] != 0

    @property
    def baud(self) -> float:
        return 2_000_000 / (self.table[4] + 1)

    @property
    def return_delay(self) -> float:
        return 2e-6 * self.table[5]

    @property
    def wheel_mode(self) -> bool:
        return self.get("cw_angle_limit") == 0 and self.get("ccw_angle_limit") == 0

    def command(self) -> ServoCommand:
        g = self.get
        return ServoCommand(bool(g("torque_enable")), g("goal_position"), g("moving_speed"), g("torque_limit"),
                            g("cw_compliance_margin"), g("ccw_compliance_margin"), g("cw_compliance_slope"),
                            g("ccw_compliance_slope"), g("punch"))

    def __repr__(self) -> str:
        return f"EmulatedServo(index={self.index}, id={self.id}{', missing' if self.missing else ''})"


def validate_write(table: bytes | bytearray, address: int, data: bytes, locked: bool) -> int:
    """Error bits a WRITE of `data` at `address` earns (0 = it may be written)."""
    end = address + len(data)
    if not data or end > ct.TABLE_SIZE:
        return RANGE
    regs = []
    a = address
    while a < end:
        r = ct.register_at(a)
        if r is None or r.address < address or r.end > end or not r.writable:
            return RANGE  # reserved, half a 16-bit register, or read-only
        if r.area is ct.Area.EEPROM and locked:
            return RANGE
        regs.append(r)
        a = r.end
    new = bytearray(table)
    new[address:end] = data
    cw, ccw = ct.get(new, "cw_angle_limit"), ct.get(new, "ccw_angle_limit")
    for r in regs:
        value = ct.get(new, r.name)
        high = ct.moving_speed_high(cw, ccw) if r.name == "moving_speed" else r.high
        if not r.low <= value <= high:
            return RANGE
        if r.name == "lock" and locked and value == 0:
            return RANGE
    if any(r.name == "goal_position" for r in regs) and not (cw == 0 and ccw == 0):
        if not cw <= ct.get(new, "goal_position") <= ccw:
            return ANGLE_LIMIT
    return 0


def _replies_to(instruction: int, status_return_level: int) -> bool:
    if instruction == Instruction.PING:
        return True
    if instruction == Instruction.READ:
        return status_return_level >= 1
    return status_return_level >= 2


@dataclass(frozen=True)
class _Reply:
    start: float  # s after the instruction's last byte
    data: bytes
    baud: float = 1_000_000
    late: bool = False

    @property
    def end(self) -> float:
        return self.start + byte_time(len(self.data), self.baud)


def _collide(replies: list[_Reply]) -> list[_Reply]:
    """Merge replies that overlap on the wire into garbled ones (bytewise AND; idle line = 1s)."""
    out: list[_Reply] = []
    for r in sorted(replies, key=lambda r: r.start):
        if out and r.start < out[-1].end:
            prev = out[-1]
            offset = round((r.start - prev.start) * prev.baud / 10)
            merged = bytearray(b"\xff" * max(len(prev.data), offset + len(r.data)))
            merged[:len(prev.data)] = prev.data
            for k, b in enumerate(r.data):
                merged[offset + k] &= b
            out[-1] = _Reply(prev.start, bytes(merged), prev.baud)
        else:
            out.append(r)
    return out


# --------------------------------------------------------------------------------------------
# The chain


COMMISSIONED = {"return_delay_time": 0}  # what the robot's servos are set to (reference §7)


class AX12Chain:
    """A daisy chain of emulated AX-12A servos on one half-duplex bus.

    ids:        servo IDs in chain order (default 1..18)
    backend:    physics of the servos (default: FollowerBackend, all at 512)
    faults:     a fault spec string or FaultSpec (see hal.emulator.faults)
    eeprom:     register values written over the factory defaults of every servo at start-up
                (default COMMISSIONED: Return Delay 0); pass {} for factory-fresh servos
    wire_timing: with `now`, delay replies by turnaround + transmission time as on a real wire
    """

    def __init__(self, ids: Iterable[int] = range(1, 19), backend: ServoBackend | None = None,
                 faults: FaultSpec | str | None = None, *, eeprom: Mapping[str, int] | None = None,
                 wire_timing: bool = True, firmware_latency: float = FIRMWARE_LATENCY,
                 eeprom_write_time: float = EEPROM_WRITE_TIME, firmware_version: int = ct.FIRMWARE_VERSION):
        ids = list(ids)
        if not ids:
            raise ValueError("a chain needs at least one servo")
        for i in ids:
            if not isinstance(i, int) or not 0 <= i <= MAX_ID:
                raise ValueError(f"servo ID must be an integer 0..{MAX_ID}, got {i!r}")
        eeprom = dict(COMMISSIONED if eeprom is None else eeprom)
        for name, value in eeprom.items():
            r = ct.BY_NAME.get(name)
            if r is None or r.area is not ct.Area.EEPROM or not r.in_range(value):
                raise ValueError(f"eeprom override {name}={value!r} is not a writable EEPROM value")
        self.backend: ServoBackend = backend if backend is not None else FollowerBackend(len(ids))
        self.injector = FaultInjector.from_spec(faults)
        unknown = self.injector.spec.servo_ids - set(ids)
        if unknown:
            raise FaultSpecError(f"fault spec names servo ID(s) {sorted(unknown)} not on the bus {ids}")
        self.wire_timing = wire_timing
        self.firmware_latency = firmware_latency
        self.eeprom_write_time = eeprom_write_time
        self._firmware_version = firmware_version
        self._eeprom = eeprom
        self.servos = [EmulatedServo(k, self._factory_table(servo_id)) for k, servo_id in enumerate(ids)]
        for s in self.servos:
            self._power_up(s)
        self._parser = StreamParser(Direction.INSTRUCTION)
        self._queue: list[tuple[float, int, bytes]] = []  # (due, seq, bytes), timed mode
        self._held: list[bytes] = []  # late replies, untimed mode
        self._seq = itertools.count()
        self.stats: Counter[str] = Counter()
        self.log: list[str] = []  # fault events as they fire
        self._last_alarms = -math.inf
        self._last_rx = -math.inf
        self._fire(self.injector.due(0.0))

    # ---- inspection ------------------------------------------------------------------------

    def servo(self, servo_id: int) -> EmulatedServo:
        """The first servo currently holding `servo_id` (missing ones included)."""
        for s in self.servos:
            if s.id == servo_id:
                return s
        raise KeyError(f"no servo with ID {servo_id} on the chain (IDs: {[s.id for s in self.servos]})")

    @property
    def ids(self) -> list[int]:
        return [s.id for s in self.servos]

    # ---- wire ------------------------------------------------------------------------------

    def feed(self, data: bytes, now: float | None = None, baud: float | None = None) -> bytes:
        """Bytes from the host in; bytes the chain puts on the wire (due by `now`) out.

        `baud`: the host's line speed, if known; servos set to another baud hear only noise.
        """
        out = bytearray()
        if now is None:
            released, self._held = self._held, []
        else:
            self._fire(self.injector.due(now))
            if self._parser.pending and now - self._last_rx > RX_GAP_TIMEOUT:
                self._parser.reset()
                self.stats["rx_gap_reset"] += 1
            self._last_rx = now
        if data and self.injector.echoes():
            self.stats["echoed"] += 1  # the echo is on the wire as the bytes go out: due now
            if now is None:
                out += data
            else:
                heapq.heappush(self._queue, (now, next(self._seq), bytes(data)))
        if now is None:
            out += b"".join(released)
        for item in self._parser.feed(data):
            if isinstance(item, Packet):
                self._execute(item, now, baud, out)
            elif item.reason is RejectReason.BAD_CHECKSUM and item.id != BROADCAST_ID:
                self._checksum_error(item, now, baud, out)
            else:
                self.stats["rx_garbage"] += 1
        if now is not None:
            out += self.poll(now)
        else:
            self._update_alarms()
        return bytes(out)

    def poll(self, now: float | None = None) -> bytes:
        """Bytes due by `now` (untimed: everything held, including late replies)."""
        if now is None:
            out, self._held = b"".join(self._held), []
            out += b"".join(d for _, _, d in sorted(self._queue))
            self._queue.clear()
            return out
        self._fire(self.injector.due(now))
        if now - self._last_alarms >= ALARM_PERIOD:
            self._update_alarms()
            self._last_alarms = now
        out = bytearray()
        while self._queue and self._queue[0][0] <= now:
            out += heapq.heappop(self._queue)[2]
        return bytes(out)

    def next_due(self) -> float | None:
        return self._queue[0][0] if self._queue else None

    # ---- power -----------------------------------------------------------------------------

    def brownout(self) -> None:
        """Every servo loses power and comes back: RAM to defaults, torque off, Lock cleared."""
        for s in self.servos:
            self._power_up(s)
        self.log.append("brownout")

    def factory_reset(self, servo: EmulatedServo) -> None:
        servo.table[:] = self._factory_table(1, commissioned=False)
        self._power_up(servo)

    # ---- internals -------------------------------------------------------------------------

    def _factory_table(self, servo_id: int, commissioned: bool = True) -> bytearray:
        table = ct.factory_image()
        ct.put(table, "firmware_version", self._firmware_version)
        if commissioned:
            for name, value in self._eeprom.items():
                ct.put(table, name, value)
        ct.put(table, "id", servo_id)
        return table

    def _power_up(self, s: EmulatedServo) -> None:
        defaults = ct.factory_image()
        s.table[_RAM_START:] = defaults[_RAM_START:]
        s.set("goal_position", self.backend.state(s.index).position)  # hold where it is
        s.set("torque_limit", s.get("max_torque"))
        s.registered = None
        s.latched = 0
        s.deaf_until = -math.inf
        self.backend.command(s.index, s.command())

    def _fire(self, events: list[FaultEvent]) -> None:
        for e in events:
            if e.kind == "brownout":
                self.brownout()
                continue
            targets = [s for s in self.servos if s.id == e.servo_id]
            if not targets:
                self.log.append(f"{e.kind}={e.servo_id}@{e.at:g}: no servo with that ID now")
                continue
            s = targets[0]
            if e.kind == "missing":
                s.missing = True
            elif e.kind == "idreset":
                self.factory_reset(s)
            else:
                s.latched |= {"overload": OVERLOAD, "overheat": OVERHEAT,
                              "undervolt": VOLTAGE}[e.kind]
            self.log.append(f"{e.kind}={e.servo_id}@{e.at:g}")

    def _listening(self, now: float | None, baud: float | None, target: int = BROADCAST_ID) -> list[EmulatedServo]:
        """Servos that hear a packet for `target` now (present, not busy, at the host's baud)."""
        out = []
        for s in self.servos:
            if (target != BROADCAST_ID and s.table[3] != target) or s.missing:
                continue
            if now is not None and now < s.deaf_until:
                self.stats["deaf"] += 1
                continue
            if baud is not None and abs(s.baud - baud) > BAUD_TOLERANCE * baud:
                continue
            out.append(s)
        return out

    def _state_errors(self, s: EmulatedServo, st: ServoState | None = None) -> int:
        st = st or self.backend.state(s.index)
        t = s.table  # direct indexing: this runs on every reply
        bits = (st.errors & _STATE_BITS) | s.latched
        if not t[12] <= st.voltage <= t[13]:  # min/max voltage limit
            bits |= VOLTAGE
        if st.temperature > t[11]:  # temperature limit
            bits |= OVERHEAT
        return bits

    def _shutdown_if(self, s: EmulatedServo, bits: int) -> None:
        t = s.table
        if bits & t[18] and (t[34] or t[35]):  # shutdown mask, torque limit
            s.set("torque_limit", 0)
            self.backend.command(s.index, s.command())
            self.stats["shutdown"] += 1

    def _update_alarms(self) -> None:
        for s in self.servos:
            if not s.missing:
                self._shutdown_if(s, self._state_errors(s))

    def _read_table(self, s: EmulatedServo, st: ServoState) -> bytearray:
        """The table with the present-value registers (36..46) filled in from the backend."""
        t = s.table
        pos, speed, load = (min(limit, max(0, v)) for v, limit in
                            ((st.position, 1023), (st.speed, 2047), (st.load, 2047)))
        t[36:47] = bytes((pos & 0xFF, pos >> 8, speed & 0xFF, speed >> 8, load & 0xFF, load >> 8,
                          min(255, max(0, st.voltage)), min(255, max(0, st.temperature)),
                          1 if s.registered else 0, t[45], 1 if st.moving else 0))
        return t

    def _apply_write(self, s: EmulatedServo, address: int, data: bytes, now: float | None) -> None:
        end = address + len(data)
        s.table[address:end] = data
        names = {r.name for r in ct.registers_in(address, len(data))}
        if "torque_limit" in names and s.get("torque_limit") > 0:
            s.latched = 0  # the host's recovery write: the injected cause counts as fixed
        if names & _MOTION_REGISTERS:
            self.backend.command(s.index, s.command())
        eeprom_bytes = max(0, min(end, ct.EEPROM_END) - address)
        if eeprom_bytes and now is not None and self.eeprom_write_time > 0:
            s.deaf_until = now + self.eeprom_write_time * eeprom_bytes

    def _run(self, s: EmulatedServo, p: Packet, now: float | None, st: ServoState) -> tuple[int, bytes]:
        """Execute one instruction on one servo; returns (transient error bits, reply params)."""
        inst, params = p.code, p.params
        if inst == Instruction.PING:
            return 0, b""
        if inst == Instruction.READ:
            if len(params) != 2:
                return INSTRUCTION, b""
            address, length = params
            if length == 0 or address + length > ct.TABLE_SIZE:
                return RANGE, b""
            table = self._read_table(s, st)
            return 0, bytes(table[address:address + length])
        if inst in (Instruction.WRITE, Instruction.REG_WRITE):
            if len(params) < 2:
                return INSTRUCTION, b""
            address, data = params[0], params[1:]
            bits = validate_write(s.table, address, data, s.locked)
            if not bits:
                if inst == Instruction.WRITE:
                    self._apply_write(s, address, data, now)
                else:
                    s.registered = (address, data)
            return bits, b""
        if inst == Instruction.ACTION:
            if s.registered is None:
                return INSTRUCTION, b""
            (address, data), s.registered = s.registered, None
            if validate_write(s.table, address, data, s.locked) == 0:  # table may have changed
                self._apply_write(s, address, data, now)
            return 0, b""
        if inst == Instruction.RESET:
            return 0, b""  # executed after the reply is built
        return INSTRUCTION, b""

    def _execute(self, p: Packet, now: float | None, baud: float | None, out: bytearray) -> None:
        self.stats["rx_packets"] += 1
        listeners = self._listening(now, baud, p.id)
        if p.code == Instruction.SYNC_WRITE:
            if p.id == BROADCAST_ID:
                self._sync_write(p, listeners, now)
            return
        if p.id == BROADCAST_ID:
            for s in listeners:
                self._run(s, p, now, self.backend.state(s.index))
                if p.code == Instruction.RESET:
                    self.factory_reset(s)
            return
        replies = []
        for s in listeners:
            # the status goes out before a write takes effect: old ID, SRL, Return Delay
            srl, servo_id, delay, baud = s.get("status_return_level"), s.id, s.return_delay, s.baud
            st = self.backend.state(s.index)
            state_bits = self._state_errors(s, st)
            bits, params = self._run(s, p, now, st)
            self._shutdown_if(s, bits | self._state_errors(s, st))  # after the write took effect
            bits |= state_bits
            if _replies_to(p.code, srl):
                replies.append(self._reply(encode_status(servo_id, bits, params), delay, baud))
            if p.code == Instruction.RESET:
                self.factory_reset(s)
        self._send(replies, now, out)

    def _sync_write(self, p: Packet, listeners: list[EmulatedServo], now: float | None) -> None:
        params = p.params
        if len(params) < 2 or params[1] == 0 or (len(params) - 2) % (params[1] + 1):
            self.stats["bad_sync_write"] += 1
            return
        address, length = params[0], params[1]
        chunks: dict[int, bytes] = {}
        for k in range(2, len(params), length + 1):
            chunks.setdefault(params[k], params[k + 1:k + 1 + length])
        for s in listeners:
            data = chunks.get(s.id)
            if data is not None and validate_write(s.table, address, data, s.locked) == 0:
                self._apply_write(s, address, data, now)

    def _checksum_error(self, item: Rejected, now: float | None, baud: float | None, out: bytearray) -> None:
        self.stats["rx_bad_checksum"] += 1
        instruction = item.raw[4] if len(item.raw) > 4 else 0
        replies = [self._reply(encode_status(s.id, CHECKSUM | self._state_errors(s)), s.return_delay, s.baud)
                   for s in self._listening(now, baud, item.id)
                   if _replies_to(instruction, s.get("status_return_level"))]
        self._send(replies, now, out)

    def _reply(self, packet: bytes, return_delay: float, baud: float) -> _Reply:
        fate = self.injector.fate()
        self.stats[f"reply_{fate.value}"] += 1
        if fate is Fate.DROP:
            packet = b""
        elif fate is Fate.CORRUPT:
            packet = self.injector.corrupt(packet)
        elif fate is Fate.TRUNCATE:
            packet = self.injector.truncate(packet)
        return _Reply(self.firmware_latency + return_delay, packet, baud, late=fate is Fate.LATE)

    def _send(self, replies: list[_Reply], now: float | None, out: bytearray) -> None:
        replies = [r for r in replies if r.data]
        if len(replies) > 1:
            self.stats["collisions"] += len(replies) - 1
        on_time = _collide([r for r in replies if not r.late])
        for r in on_time + [r for r in replies if r.late]:
            self._emit(out, r, now)

    def _emit(self, out: bytearray, r: _Reply, now: float | None) -> None:
        if now is None:
            if r.late:
                self._held.append(r.data)
            else:
                out += r.data
            return
        due = now
        if self.wire_timing:
            due += r.end
        if r.late:
            due += self.injector.late_by
        heapq.heappush(self._queue, (due, next(self._seq), r.data))


def parse_ids(text: str) -> list[int]:
    """'1-18' or '1,2,5-7' -> IDs; raises ValueError naming the bad part."""
    ids: list[int] = []
    for part in text.split(","):
        part = part.strip()
        lo, dash, hi = part.partition("-")
        try:
            span = range(int(lo), int(hi) + 1) if dash else [int(lo)]
        except ValueError:
            raise ValueError(f"bad servo ID list item {part!r} in {text!r}") from None
        for i in span:
            if not 0 <= i <= MAX_ID:
                raise ValueError(f"servo ID {i} out of range 0..{MAX_ID} in {text!r}")
        ids.extend(span)
    if not ids:
        raise ValueError(f"no servo IDs in {text!r}")
    return ids


__all__ = [
    "AX12Chain", "COMMISSIONED", "EmulatedServo", "FollowerBackend", "ServoBackend", "ServoCommand",
    "ServoState", "UNDOCUMENTED", "parse_ids", "validate_write",
]
