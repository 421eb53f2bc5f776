"""Protocol 1.0 driver for a chain of AX-12A servos on the ROBOTIS dynamixel-sdk.

Reads are individual READ round trips (the AX-12 has no sync/bulk read); goals go out in one
broadcast SYNC_WRITE. On top of the SDK this adds what a 10 ms control tick needs
(reference §3, §4, §7):

* a per-packet timeout of a few ms instead of the SDK's hard-wired ~34 ms, and a read that
  blocks in select() instead of busy-polling (frees the core and the GIL);
* every reply checked again (ID, LENGTH against the request, error byte decoded bit by bit),
  an echoing adapter tolerated, so a bad reply is a flagged sample, never an exception;
* per-servo samples with age and flags; a servo that keeps timing out is marked lost and only
  re-probed every few ticks, so it cannot eat the tick;
* a start-up self-check (IDs, duplicates, a servo reset to ID 1, model, Return Delay, angle
  limits, voltage) and recovery helpers for alarm shutdowns and brown-outs.

Single-threaded by design: one DynamixelBus per port, used from one thread (the SDK's port
"busy" flag is not a lock; an internal lock only guards against accidents).
"""
from __future__ import annotations

import enum
import operator
import select
import threading
import time
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import serial
from dynamixel_sdk import (
    COMM_RX_CORRUPT,
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
    GroupSyncWrite,
    PacketHandler,
    PortHandler,
)

from hal import control_table as ct
from hal.protocol1 import (
    BROADCAST_ID,
    MAX_ID,
    Direction,
    ErrorBit,
    Instruction,
    StreamParser,
    Packet,
    checksum,
    decode_error,
    wire_time_model,
)

__all__ = [
    "Comm", "DriverError", "DynamixelBus", "RamSettings", "Reply", "SampleFlag", "SelfCheckReport",
    "ServoReport", "ServoSample", "classify_reply", "wire_time_model",
]

DEFAULT_LATENCY_TIMER_MS = 1.0  # FTDI with ASYNC_LOW_LATENCY / the udev rule (reference §4.3)
EEPROM_SETTLE_S = 0.010  # an AX-12 is deaf ~6 ms per EEPROM byte written
_REFUSAL_BITS = ErrorBit.RANGE | ErrorBit.INSTRUCTION | ErrorBit.CHECKSUM  # servo rejected the packet
_ALARM_BITS = ErrorBit.OVERLOAD | ErrorBit.OVERHEAT | ErrorBit.VOLTAGE
_MAX_FOREIGN_PACKETS = 32


class DriverError(RuntimeError):
    """The port cannot be used (cannot open, unsupported baud); the message says why."""


class Comm(enum.Enum):
    OK = "ok"  # a well-formed status from the addressed servo
    SENT = "sent"  # no status expected (broadcast, sync write, Status Return Level < 2)
    TIMEOUT = "timeout"  # nothing came back
    CORRUPT = "corrupt"  # something came back, but not a valid status for this request
    FAILED = "failed"  # could not transmit (port busy, TX error)


@dataclass(frozen=True)
class Reply:
    comm: Comm
    error: int = 0  # status error byte (0 unless comm is OK)
    data: bytes = b""  # READ data, exactly the requested length when comm is OK
    detail: str = ""

    @property
    def ok(self) -> bool:
        """The servo answered and accepted the instruction (alarm bits may still be set)."""
        return self.comm in (Comm.OK, Comm.SENT) and not self.error & _REFUSAL_BITS

    @property
    def errors(self) -> tuple[str, ...]:
        return decode_error(self.error)


def classify_reply(tx: Sequence[int], rx: Sequence[int] | None, result: int,
                   read_length: int | None = None) -> Reply:
    """Judge what the SDK returned for instruction `tx` (pure; never raises on any input).

    The SDK accepts a packet once header, LENGTH and checksum look right; it does not check
    that the LENGTH fits the request, so a short error status to a READ (or an echo) would make
    its read2ByteTxRx index past the data. Here the reply must be a status from the addressed
    ID, with exactly `read_length` data bytes unless the servo refused the instruction.
    """
    if result == COMM_RX_TIMEOUT:
        return Reply(Comm.TIMEOUT, detail="no status packet")
    if result == COMM_RX_CORRUPT:
        return Reply(Comm.CORRUPT, detail="bad checksum or truncated status")
    if result != COMM_SUCCESS:
        return Reply(Comm.FAILED, detail=f"dynamixel-sdk result {result}")
    try:
        rx = bytes(rx or b"")
        want_id = int(tx[2])
    except (TypeError, ValueError, IndexError):
        return Reply(Comm.CORRUPT, detail="unreadable packet")
    if len(rx) < 6 or rx[:2] != b"\xff\xff":
        return Reply(Comm.CORRUPT, detail=f"short or headerless status: {rx.hex(' ')}")
    servo_id, length, error = rx[2], rx[3], rx[4]
    if servo_id != want_id:
        return Reply(Comm.CORRUPT, detail=f"status from ID {servo_id}, asked ID {want_id}")
    if length < 2 or len(rx) < length + 4:
        return Reply(Comm.CORRUPT, detail=f"status LENGTH {length} does not fit {len(rx)} bytes")
    if rx[length + 3] != checksum(rx[2:length + 3]):
        return Reply(Comm.CORRUPT, detail="status checksum mismatch")
    if error & 0x80:
        return Reply(Comm.CORRUPT, detail=f"error byte {error:#04x} has bit 7 set")
    data = rx[5:length + 3]
    if error & _REFUSAL_BITS and not data:
        return Reply(Comm.OK, error, detail="instruction refused: " + ", ".join(decode_error(error)))
    expected = read_length if read_length is not None else 0
    if len(data) != expected:
        return Reply(Comm.CORRUPT, detail=f"status carries {len(data)} data bytes, expected {expected}")
    return Reply(Comm.OK, error, data)


def _integer(value) -> int | None:
    try:
        return operator.index(value)
    except TypeError:
        return None


def _is_echo(rx: Sequence[int] | None, tx: Sequence[int]) -> bool:
    n = tx[3] + 4 if len(tx) > 3 else 0
    return rx is not None and n > 0 and list(rx[:n]) == list(tx[:n])


class _AX12PortHandler(PortHandler):
    """PortHandler with a sized per-packet timeout and a select()-blocking read."""

    def __init__(self, port_name: str, margin_ms: float):
        super().__init__(port_name)
        self.margin_ms = margin_ms
        self.cap_ms: float | None = None  # this transaction may not wait longer (the tick's clock)

    def setPacketTimeout(self, packet_length):  # noqa: N802 (SDK name)
        # the SDK's version adds 2 x LATENCY_TIMER(16 ms) + 2 ms: ~34 ms per missing servo
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = self.tx_time_per_byte * packet_length + self.margin_ms
        if self.cap_ms is not None:
            self.packet_timeout = min(self.packet_timeout, self.cap_ms)

    def readPort(self, length):  # noqa: N802 (SDK name)
        # The SDK polls a non-blocking port in a tight loop; wait for bytes or the deadline.
        fd = getattr(self.ser, "fd", None)
        if fd is not None and self.ser.in_waiting == 0:
            remaining = (self.packet_timeout - self.getTimeSinceStart()) / 1000.0
            if remaining > 0:
                select.select([fd], [], [], remaining)
        return self.ser.read(length)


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
# Self-check report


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


# --------------------------------------------------------------------------------------------
# The driver


class DynamixelBus:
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
        self.port_name = port
        self.baud = baud
        margin = packet_timeout_ms if packet_timeout_ms is not None else 2 * latency_timer_ms + 1.0
        if margin <= 0:
            raise ValueError(f"packet timeout must be > 0 ms, got {margin}")
        self.packet_timeout_ms = margin
        self.lost_after = lost_after
        self.reprobe_every = reprobe_every
        self.ram = ram or RamSettings()
        self.torque_enabled = False  # what we last commanded
        self.tick = 0
        self.low_latency: bool | None = None
        self.low_latency_error = ""
        self.echoes_seen = 0
        self._port = _AX12PortHandler(port, margin)
        self._ph = PacketHandler(1.0)
        self._health = {i: _Health() for i in self.ids}
        self._srl: dict[int, int] = {}  # known Status Return Levels (default assumed 2)
        self._sync: dict[tuple[int, int], GroupSyncWrite] = {}
        self._lock = threading.Lock()
        self._open = False

    # ---- lifecycle -------------------------------------------------------------------------

    def open(self) -> "DynamixelBus":
        try:
            ok = self._port.setBaudRate(self.baud)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DriverError(f"cannot open servo port {self.port_name}: {exc}") from None
        if not ok:
            raise DriverError(f"baud {self.baud} is not one dynamixel-sdk supports")
        self._open = True
        try:  # FTDI: 1 ms latency timer; a pty (emulator) refuses the ioctl
            self._port.ser.set_low_latency_mode(True)
            self.low_latency = True
        except (ValueError, OSError, NotImplementedError, AttributeError) as exc:
            self.low_latency, self.low_latency_error = False, str(exc)
        return self

    def close(self) -> None:
        if self._open:
            self._open = False
            try:
                self._port.closePort()
            except (serial.SerialException, OSError):
                pass

    def __enter__(self) -> "DynamixelBus":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- transactions ----------------------------------------------------------------------

    def _require_open(self) -> None:
        if not self._open:
            raise DriverError(f"servo port {self.port_name} is not open")

    def _transact(self, tx: list[int], read_length: int | None) -> Reply:
        self._require_open()
        with self._lock:
            try:
                rx, result, _ = self._ph.txRxPacket(self._port, tx)
                if result == COMM_SUCCESS and _is_echo(rx, tx):
                    # an adapter that echoes TX: the real status, if any, follows the echo
                    self.echoes_seen += 1
                    rx2, result2 = self._next_status(tx[2])
                    if result2 != COMM_RX_TIMEOUT or tx[4] != Instruction.PING:
                        rx, result = rx2, result2
                    # else: a PING status with the voltage bit is byte-identical to the echo
            except (serial.SerialException, OSError) as exc:
                self._port.is_using = False
                return Reply(Comm.FAILED, detail=f"serial error: {exc}")
        return classify_reply(tx, rx, result, read_length)

    def _next_status(self, servo_id: int) -> tuple[list[int] | None, int]:
        # bounded: a line babbling valid packets of other IDs must not keep us here
        for _ in range(_MAX_FOREIGN_PACKETS):
            rx, result = self._ph.rxPacket(self._port)
            if result != COMM_SUCCESS or rx[2] == servo_id:
                return rx, result
        return None, COMM_RX_CORRUPT

    def _send_only(self, tx: list[int]) -> Reply:
        self._require_open()
        with self._lock:
            try:
                result = self._ph.txPacket(self._port, tx)
            except (serial.SerialException, OSError) as exc:
                result = None
                detail = f"serial error: {exc}"
            finally:
                self._port.is_using = False
        if result == COMM_SUCCESS:
            return Reply(Comm.SENT)
        return Reply(Comm.FAILED, detail=detail if result is None else f"dynamixel-sdk result {result}")

    @staticmethod
    def _packet(servo_id: int, instruction: int, params: bytes | Sequence[int] = ()) -> list[int]:
        if not isinstance(servo_id, int) or not 0 <= servo_id <= BROADCAST_ID:
            raise ValueError(f"servo ID must be 0..{MAX_ID} or {BROADCAST_ID}, got {servo_id!r}")
        params = list(params)
        if any(not isinstance(b, int) or not 0 <= b <= 255 for b in params):
            raise ValueError(f"packet parameters must be bytes 0..255: {params}")
        return [0xFF, 0xFF, servo_id, len(params) + 2, int(instruction), *params, 0]

    def ping(self, servo_id: int) -> Reply:
        return self._transact(self._packet(servo_id, Instruction.PING), None)

    def read(self, servo_id: int, address: int, length: int, *, timeout_ms: float | None = None) -> Reply:
        """READ round trip. timeout_ms caps this read's packet timeout (never lengthens it): the
        HAL gives a read started late in a tick only what is left before the tick's limit. A
        reply later than that is flushed before the next packet (the SDK clears the port)."""
        if not 0 <= address <= 255 or not 1 <= length <= 255:
            raise ValueError(f"bad READ address {address} / length {length}")
        if timeout_ms is not None and not timeout_ms > 0:
            raise ValueError(f"READ timeout must be > 0 ms, got {timeout_ms}")
        tx = self._packet(servo_id, Instruction.READ, (address, length))
        if timeout_ms is None:
            return self._transact(tx, length)
        self._port.cap_ms = timeout_ms
        try:
            return self._transact(tx, length)
        finally:
            self._port.cap_ms = None

    def write(self, servo_id: int, address: int, data: bytes | Sequence[int], *, wait_status: bool | None = None) -> Reply:
        """WRITE; waits for the status unless the servo's Status Return Level is < 2."""
        tx = self._packet(servo_id, Instruction.WRITE, [address, *data])
        if wait_status is None:
            wait_status = servo_id != BROADCAST_ID and self._srl.get(servo_id, 2) >= 2
        return self._transact(tx, None) if wait_status else self._send_only(tx)

    def sync_write(self, address: int, length: int, values: Mapping[int, bytes | Sequence[int]]) -> Reply:
        """One broadcast SYNC_WRITE (no reply) of `length` bytes per servo."""
        if not values:
            return Reply(Comm.SENT, detail="nothing to write")
        group = self._sync.get((address, length))
        if group is None:
            group = self._sync[(address, length)] = GroupSyncWrite(self._port, self._ph, address, length)
        group.clearParam()
        for servo_id, data in values.items():
            sid, data = _integer(servo_id), [_integer(b) for b in data]
            if sid is None or not 0 <= sid <= MAX_ID or len(data) != length or any(
                    b is None or not 0 <= b <= 255 for b in data):
                raise ValueError(f"sync write to ID {servo_id!r}: need {length} bytes 0..255, got {data}")
            group.addParam(sid, data)  # exact length: GroupSyncWrite would accept a short list
        self._require_open()
        with self._lock:
            try:
                result = group.txPacket()
            except (serial.SerialException, OSError) as exc:
                self._port.is_using = False
                return Reply(Comm.FAILED, detail=f"serial error: {exc}")
        return Reply(Comm.SENT) if result == COMM_SUCCESS else Reply(Comm.FAILED, detail=f"dynamixel-sdk result {result}")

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
            t = _integer(ticks)  # numpy integers welcome, floats are a caller's bug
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
        """Check the chain before torque on; returns a report (see SelfCheckReport.format).

        Pings every expected ID and the factory ID 1; reads each answering servo's whole
        control table; listens after each PING for a second status with the same ID (two
        servos at different Return Delays) and reads Present Position a few times to catch two
        servos with the same Return Delay garbling each other. With fix_return_delay, writes
        Return Delay 0 to servos that have another value (EEPROM; once, at commissioning).
        """
        expected = tuple(self.ids if expected_ids is None else expected_ids)
        probe = list(expected) + ([1] if 1 not in expected else [])
        servos: dict[int, ServoReport] = {}
        for sid in probe:
            rep = ServoReport(sid)
            reply = self.ping(sid)
            if reply.comm is Comm.TIMEOUT:
                reply = self.ping(sid)  # one retry: a single lost reply is not a missing servo
            rep.answered = reply.comm in (Comm.OK, Comm.CORRUPT)
            if reply.comm is Comm.CORRUPT:
                rep.corrupt_replies += 1
            if rep.answered:
                rep.duplicate = self._extra_status(sid, duplicate_window_s)
            if rep.answered or sid in expected:
                servos[sid] = rep
            if rep.answered:
                self._inspect(rep, fix_return_delay, angle_limits, min_voltage, max_voltage,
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

    def _extra_status(self, servo_id: int, window_s: float) -> bool:
        """Listen a moment after a reply: a second status with the same ID means a duplicate."""
        time.sleep(window_s)
        try:
            n = self._port.getBytesAvailable()
            data = bytes(self._port.readPort(n)) if n else b""
        except (serial.SerialException, OSError):
            return False
        return any(isinstance(p, Packet) and p.id == servo_id
                   for p in StreamParser(Direction.STATUS).feed(data))

    def _read_retry(self, servo_id: int, address: int, length: int, rep: ServoReport, tries: int = 3) -> Reply:
        reply = Reply(Comm.TIMEOUT)
        for _ in range(tries):
            reply = self.read(servo_id, address, length)
            if reply.comm is Comm.OK:
                break
            if reply.comm is Comm.CORRUPT:
                rep.corrupt_replies += 1
        return reply

    def _inspect(self, rep: ServoReport, fix_return_delay: bool, angle_limits, min_v: float, max_v: float,
                 window_s: float, position_probes: int) -> None:
        sid = rep.id
        table = self._read_retry(sid, 0, ct.TABLE_SIZE, rep)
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
        self._srl[sid] = rep.status_return_level
        if window_s > 0 and not rep.duplicate:
            rep.duplicate = self._extra_status(sid, window_s)
        for _ in range(position_probes):
            self._read_retry(sid, 36, 2, rep, tries=1)
        if rep.corrupt_replies and not rep.duplicate:
            rep.warnings.append(f"{rep.corrupt_replies} corrupt replies: a noisy line, or two servos "
                                "with this ID answering at once")
        if rep.model_number != ct.MODEL_NUMBER_AX12:
            rep.problems.append(f"model number {rep.model_number}, not an AX-12 ({ct.MODEL_NUMBER_AX12})")
        if rep.return_delay_us:
            if fix_return_delay and not rep.locked:
                w = self.write(sid, 5, (0,))
                time.sleep(EEPROM_SETTLE_S)
                after = self.read(sid, 5, 1)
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
        if table.error & ErrorBit.VOLTAGE or not min_v <= rep.voltage <= max_v:
            msg = f"supply {rep.voltage:.1f} V outside {min_v:.1f}..{max_v:.1f} V"
            (rep.problems if table.error & ErrorBit.VOLTAGE else rep.warnings).append(msg)
        if table.error & (ErrorBit.OVERLOAD | ErrorBit.OVERHEAT):
            rep.problems.append(f"alarm: {'+'.join(decode_error(table.error & _ALARM_BITS))}")
        if rep.torque_limit == 0:
            rep.problems.append("torque limit 0 (alarm shutdown): recover_shutdown() rewrites it")
        if rep.torque_enabled:
            rep.warnings.append("torque already enabled")
