"""Byte-level emulation of a daisy chain of AX-12A servos speaking protocol 1.0.

Pure: `AX12Chain.feed(bytes) -> bytes` returns what the chain puts on the wire; there is no
I/O and no clock inside. Pass `now` (seconds, any epoch) to get timing: replies are then due
later and collected with `poll`; without it every reply comes back at once. Firmware behaviour
follows shared/reference/dynamixel-ax12.md; choices where the reference marks the real
behaviour as unknown (†) are listed in UNDOCUMENTED. Parts: `hal.emulator.servo_backend`
(physical state), `hal.emulator.firmware` (`EmulatedServo`), `hal.emulator.wire` (timing).

Details: docs/design/emulator.md ("The bus").
"""
from __future__ import annotations

import heapq
import itertools
import math
from collections import Counter
from typing import Iterable, Mapping

from hal import control_table as ct
from hal.emulator.faults import Fate, FaultEvent, FaultInjector, FaultSpec, FaultSpecError
from hal.emulator.firmware import (
    CHECKSUM,
    EEPROM_WRITE_TIME,
    FIRMWARE_LATENCY,
    OVERHEAT,
    OVERLOAD,
    VOLTAGE,
    EmulatedServo,
    replies_to,
    validate_write,
)
from hal.emulator.servo_backend import FollowerBackend, ServoBackend, ServoCommand, ServoState
from hal.emulator.wire import WireReply, collide
from hal.protocol1 import (
    BROADCAST_ID,
    MAX_ID,
    Direction,
    Instruction,
    Packet,
    Rejected,
    RejectReason,
    StreamParser,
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

BAUD_TOLERANCE = 0.03  # a UART tolerates about 3 % baud mismatch
RX_GAP_TIMEOUT = 0.05  # s of silence after which a half-received packet is dropped
# The firmware checks its alarms at 1 kHz. Here an addressed servo is checked on every reply
# (all the host can observe) and the whole chain every ALARM_PERIOD, which keeps the pty loop cheap.
ALARM_PERIOD = 0.01  # s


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
            s.power_up(self.backend)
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
            s.power_up(self.backend)
        self.log.append("brownout")

    def factory_reset(self, servo: EmulatedServo) -> None:
        servo.table[:] = self._factory_table(1, commissioned=False)
        servo.power_up(self.backend)

    # ---- internals -------------------------------------------------------------------------

    def _factory_table(self, servo_id: int, commissioned: bool = True) -> bytearray:
        table = ct.factory_image()
        ct.put(table, "firmware_version", self._firmware_version)
        if commissioned:
            for name, value in self._eeprom.items():
                ct.put(table, name, value)
        ct.put(table, "id", servo_id)
        return table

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
        return s.state_errors(st or self.backend.state(s.index))

    def _shutdown_if(self, s: EmulatedServo, bits: int) -> None:
        if s.shutdown_if(bits, self.backend):
            self.stats["shutdown"] += 1

    def _update_alarms(self) -> None:
        for s in self.servos:
            if not s.missing:
                self._shutdown_if(s, self._state_errors(s))

    def _execute(self, p: Packet, now: float | None, baud: float | None, out: bytearray) -> None:
        self.stats["rx_packets"] += 1
        listeners = self._listening(now, baud, p.id)
        if p.code == Instruction.SYNC_WRITE:
            if p.id == BROADCAST_ID:
                self._sync_write(p, listeners, now)
            return
        if p.id == BROADCAST_ID:
            for s in listeners:
                s.run(p, now, self.backend.state(s.index), self.backend, self.eeprom_write_time)
                if p.code == Instruction.RESET:
                    self.factory_reset(s)
            return
        replies = []
        for s in listeners:
            # the status goes out before a write takes effect: old ID, SRL, Return Delay
            srl, servo_id, delay, baud = s.get("status_return_level"), s.id, s.return_delay, s.baud
            st = self.backend.state(s.index)
            state_bits = s.state_errors(st)
            bits, params = s.run(p, now, st, self.backend, self.eeprom_write_time)
            self._shutdown_if(s, bits | s.state_errors(st))  # after the write took effect
            bits |= state_bits
            if replies_to(p.code, srl):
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
                s.apply_write(address, data, now, self.backend, self.eeprom_write_time)

    def _checksum_error(self, item: Rejected, now: float | None, baud: float | None, out: bytearray) -> None:
        self.stats["rx_bad_checksum"] += 1
        instruction = item.raw[4] if len(item.raw) > 4 else 0
        replies = [self._reply(encode_status(s.id, CHECKSUM | self._state_errors(s)), s.return_delay, s.baud)
                   for s in self._listening(now, baud, item.id)
                   if replies_to(instruction, s.get("status_return_level"))]
        self._send(replies, now, out)

    def _reply(self, packet: bytes, return_delay: float, baud: float) -> WireReply:
        fate = self.injector.fate()
        self.stats[f"reply_{fate.value}"] += 1
        if fate is Fate.DROP:
            packet = b""
        elif fate is Fate.CORRUPT:
            packet = self.injector.corrupt(packet)
        elif fate is Fate.TRUNCATE:
            packet = self.injector.truncate(packet)
        return WireReply(self.firmware_latency + return_delay, packet, baud, late=fate is Fate.LATE)

    def _send(self, replies: list[WireReply], now: float | None, out: bytearray) -> None:
        replies = [r for r in replies if r.data]
        if len(replies) > 1:
            self.stats["collisions"] += len(replies) - 1
        on_time = collide([r for r in replies if not r.late])
        for r in on_time + [r for r in replies if r.late]:
            self._emit(out, r, now)

    def _emit(self, out: bytearray, r: WireReply, now: float | None) -> None:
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
