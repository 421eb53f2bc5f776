"""Dynamixel protocol 1.0 codec: packets, checksum, error bits and an incremental stream parser.

Pure: no I/O, no clock. Both directions share one framing,

    FF FF ID LENGTH CODE P1..Pn CHECKSUM     LENGTH = n + 2,  CHECKSUM = ~(ID+LENGTH+CODE+ΣP) & 0xFF

where CODE is the instruction (host -> servo) or the error byte (servo -> host).
Facts: shared/reference/dynamixel-ax12.md §1, §4.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Iterable, Mapping

HEADER = b"\xff\xff"
BROADCAST_ID = 0xFE
MAX_ID = 0xFD  # 253: highest ID a servo can have
# dynamixel-sdk refuses to send or accept packets longer than 250 bytes in total; the AX-12
# firmware buffer is not documented, so the SDK's limit is the one both sides agree on.
MAX_PACKET = 250
MAX_LENGTH = MAX_PACKET - 4  # largest LENGTH byte a packet may carry
MAX_PARAMS = MAX_LENGTH - 2
BITS_PER_BYTE = 10  # 8N1


class ProtocolError(ValueError):
    """A packet that cannot be built from the given values; the message says which value."""


class Instruction(enum.IntEnum):
    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    RESET = 0x06  # factory reset (EEPROM to defaults, ID back to 1)
    SYNC_WRITE = 0x83
    BULK_READ = 0x92  # MX/X only; an AX-12 treats it as unknown


class ErrorBit(enum.IntFlag):
    VOLTAGE = 0x01
    ANGLE_LIMIT = 0x02
    OVERHEAT = 0x04
    RANGE = 0x08
    CHECKSUM = 0x10
    OVERLOAD = 0x20
    INSTRUCTION = 0x40


ERROR_NAMES: tuple[tuple[int, str], ...] = (
    (ErrorBit.VOLTAGE, "voltage"),
    (ErrorBit.ANGLE_LIMIT, "angle_limit"),
    (ErrorBit.OVERHEAT, "overheat"),
    (ErrorBit.RANGE, "range"),
    (ErrorBit.CHECKSUM, "checksum"),
    (ErrorBit.OVERLOAD, "overload"),
    (ErrorBit.INSTRUCTION, "instruction"),
    (0x80, "bit7"),  # never set by a servo; named so a corrupt byte is still fully described
)


def decode_error(error: int) -> tuple[str, ...]:
    """All set bits of a status error byte, in bit order (the SDK names only the first one)."""
    return tuple(name for mask, name in ERROR_NAMES if error & mask)


def checksum(body: Iterable[int]) -> int:
    """Checksum over ID, LENGTH, CODE and parameters (everything between header and checksum)."""
    return ~sum(body) & 0xFF


# --------------------------------------------------------------------------------------------
# Encoding


def _check_byte(name: str, value: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= 0xFF:
        raise ProtocolError(f"{name} must be an integer 0..255, got {value!r}")


def _params_bytes(params: Iterable[int] | bytes) -> bytes:
    try:
        data = bytes(params)
    except (TypeError, ValueError) as exc:
        raise ProtocolError(f"parameters must be bytes 0..255: {exc}") from None
    if len(data) > MAX_PARAMS:
        raise ProtocolError(f"{len(data)} parameter bytes exceed the {MAX_PARAMS}-byte limit")
    return data


def encode_packet(packet_id: int, code: int, params: Iterable[int] | bytes = b"") -> bytes:
    """Frame one packet (either direction)."""
    _check_byte("ID", packet_id)
    if packet_id == 0xFF:
        raise ProtocolError("ID 0xFF is not valid (it would read as a header byte)")
    _check_byte("instruction/error", code)
    data = _params_bytes(params)
    body = bytes((packet_id, len(data) + 2, code)) + data
    return HEADER + body + bytes((checksum(body),))


def encode_instruction(packet_id: int, instruction: int, params: Iterable[int] | bytes = b"") -> bytes:
    if not 0 <= packet_id <= BROADCAST_ID:
        raise ProtocolError(f"instruction ID must be 0..{MAX_ID} or {BROADCAST_ID} (broadcast), got {packet_id!r}")
    return encode_packet(packet_id, instruction, params)


def encode_status(servo_id: int, error: int = 0, params: Iterable[int] | bytes = b"") -> bytes:
    if not isinstance(servo_id, int) or not 0 <= servo_id <= MAX_ID:
        raise ProtocolError(f"status ID must be 0..{MAX_ID}, got {servo_id!r}")
    if not isinstance(error, int) or not 0 <= error <= 0x7F:
        raise ProtocolError(f"status error byte must be 0..0x7F, got {error!r}")
    return encode_packet(servo_id, error, params)


def _address(address: int) -> None:
    _check_byte("address", address)


def ping(servo_id: int) -> bytes:
    return encode_instruction(servo_id, Instruction.PING)


def read(servo_id: int, address: int, length: int) -> bytes:
    _address(address)
    _check_byte("read length", length)
    return encode_instruction(servo_id, Instruction.READ, (address, length))


def write(servo_id: int, address: int, data: Iterable[int] | bytes) -> bytes:
    _address(address)
    return encode_instruction(servo_id, Instruction.WRITE, bytes((address,)) + _params_bytes(data))


def reg_write(servo_id: int, address: int, data: Iterable[int] | bytes) -> bytes:
    _address(address)
    return encode_instruction(servo_id, Instruction.REG_WRITE, bytes((address,)) + _params_bytes(data))


def action(servo_id: int = BROADCAST_ID) -> bytes:
    return encode_instruction(servo_id, Instruction.ACTION)


def reset(servo_id: int) -> bytes:
    return encode_instruction(servo_id, Instruction.RESET)


def sync_write(address: int, length: int, data: Mapping[int, Iterable[int] | bytes]) -> bytes:
    """One broadcast SYNC_WRITE of `length` bytes at `address` to every ID in `data`."""
    _address(address)
    _check_byte("sync write length", length)
    if length == 0:
        raise ProtocolError("sync write length must be at least 1")
    params = bytearray((address, length))
    for servo_id, values in data.items():
        if not isinstance(servo_id, int) or not 0 <= servo_id <= MAX_ID:
            raise ProtocolError(f"sync write ID must be 0..{MAX_ID}, got {servo_id!r}")
        chunk = _params_bytes(values)
        if len(chunk) != length:
            raise ProtocolError(f"sync write data for ID {servo_id} has {len(chunk)} bytes, expected {length}")
        params.append(servo_id)
        params += chunk
    return encode_instruction(BROADCAST_ID, Instruction.SYNC_WRITE, params)


def u16(value: int) -> bytes:
    """A 16-bit register value, little-endian (low byte at the lower address)."""
    if not isinstance(value, int) or not 0 <= value <= 0xFFFF:
        raise ProtocolError(f"16-bit value must be 0..65535, got {value!r}")
    return bytes((value & 0xFF, value >> 8))


# --------------------------------------------------------------------------------------------
# Decoding


class Direction(enum.Enum):
    INSTRUCTION = "instruction"  # host -> servo: ID 0..254, CODE = instruction
    STATUS = "status"  # servo -> host: ID 0..253, CODE = error byte 0..0x7F


class RejectReason(enum.Enum):
    GARBAGE = "bytes outside any packet"
    BAD_ID = "invalid ID"
    BAD_LENGTH = "invalid LENGTH"
    BAD_ERROR_BYTE = "error byte has bit 7 set"
    BAD_CHECKSUM = "checksum mismatch"


@dataclass(frozen=True)
class Packet:
    id: int
    code: int  # instruction (host -> servo) or error byte (servo -> host)
    params: bytes

    @property
    def error_names(self) -> tuple[str, ...]:
        return decode_error(self.code)

    def encode(self) -> bytes:
        return encode_packet(self.id, self.code, self.params)


@dataclass(frozen=True)
class Rejected:
    reason: RejectReason
    raw: bytes  # the bytes the parser gave up on
    id: int | None = None  # claimed ID, for a framed packet whose checksum failed

    def __str__(self) -> str:
        who = f" (ID {self.id})" if self.id is not None else ""
        return f"{self.reason.value}{who}: {self.raw.hex(' ')}"


class StreamParser:
    """Incremental packet parser: feed bytes as they arrive, get complete packets back.

    Never raises on input. Bytes that cannot start a packet are reported as GARBAGE; a framed
    packet with a bad LENGTH, ID or checksum is reported and the parser resynchronises one byte
    after its header, so a good packet swallowed by a corrupt LENGTH is still found. At most one
    incomplete packet (< MAX_PACKET bytes) is held between calls.
    """

    def __init__(self, direction: Direction = Direction.INSTRUCTION, max_length: int = MAX_LENGTH):
        if not 2 <= max_length <= 255:
            raise ValueError(f"max_length must be 2..255, got {max_length}")
        self.direction = direction
        self.max_length = max_length
        self._buf = bytearray()

    @property
    def pending(self) -> int:
        """Bytes held as the start of an incomplete packet."""
        return len(self._buf)

    def reset(self) -> bytes:
        """Drop a partial packet (e.g. after an inter-byte timeout); returns what was dropped."""
        dropped, self._buf = bytes(self._buf), bytearray()
        return dropped

    def feed(self, data: bytes | bytearray) -> list[Packet | Rejected]:
        buf = self._buf
        buf += data
        out: list[Packet | Rejected] = []
        pos, end = 0, len(buf)
        max_id = BROADCAST_ID if self.direction is Direction.INSTRUCTION else MAX_ID
        while pos < end:
            start = buf.find(HEADER, pos)
            if start < 0:
                # keep a trailing 0xFF: it may be the first header byte of the next packet
                keep = end - 1 if buf[end - 1] == 0xFF else end
                if keep > pos:
                    out.append(Rejected(RejectReason.GARBAGE, bytes(buf[pos:keep])))
                pos = keep
                break
            if start > pos:
                out.append(Rejected(RejectReason.GARBAGE, bytes(buf[pos:start])))
                pos = start
            if end - pos < 4:
                break
            packet_id, length = buf[pos + 2], buf[pos + 3]
            if packet_id == 0xFF:  # a third preamble byte: slide by one and look again
                out.append(Rejected(RejectReason.GARBAGE, bytes(buf[pos:pos + 1])))
                pos += 1
                continue
            if packet_id > max_id:
                out.append(Rejected(RejectReason.BAD_ID, bytes(buf[pos:pos + 4])))
                pos += 2
                continue
            if length < 2 or length > self.max_length:
                out.append(Rejected(RejectReason.BAD_LENGTH, bytes(buf[pos:pos + 4])))
                pos += 2
                continue
            total = length + 4
            if end - pos < total:
                break
            raw = bytes(buf[pos:pos + total])
            if raw[-1] != checksum(raw[2:-1]):
                out.append(Rejected(RejectReason.BAD_CHECKSUM, raw, packet_id))
                pos += 2
                continue
            if self.direction is Direction.STATUS and raw[4] & 0x80:
                out.append(Rejected(RejectReason.BAD_ERROR_BYTE, raw, packet_id))
                pos += 2
                continue
            out.append(Packet(packet_id, raw[4], raw[5:-1]))
            pos += total
        del buf[:pos]
        return out


def parse_packets(data: bytes, direction: Direction = Direction.STATUS) -> list[Packet]:
    """The complete, valid packets in `data` (a one-shot convenience over StreamParser)."""
    return [p for p in StreamParser(direction).feed(data) if isinstance(p, Packet)]


# --------------------------------------------------------------------------------------------
# Timing


def byte_time(n_bytes: int, baud: int = 1_000_000) -> float:
    """Seconds `n_bytes` occupy the wire (8N1: 10 bit times per byte)."""
    return n_bytes * BITS_PER_BYTE / baud


READ_LATENCY_US = 22.0  # AX-12 firmware turnaround for a READ with RDT 0 (reference §1.5)


def wire_time_model(
    n_servos: int,
    read_bytes: int,
    baud: int = 1_000_000,
    return_delay_us: float = 0.0,
    goal_bytes: int = 2,
    firmware_latency_us: float = READ_LATENCY_US,
) -> float:
    """Wire-bound seconds for one cycle: one READ of `read_bytes` per servo + one SYNC_WRITE.

    Per READ: an 8-byte instruction, the servo's turnaround (firmware latency + Return Delay),
    a (6 + read_bytes)-byte status. The SYNC_WRITE of `goal_bytes` per servo has no reply.
    Reference §4.2: 18 servos, 2 bytes, 1 Mbps, RDT 0 -> 3.90 ms.
    """
    if n_servos < 0 or read_bytes < 0 or goal_bytes < 0 or baud <= 0:
        raise ValueError("n_servos, read_bytes and goal_bytes must be >= 0 and baud > 0")
    per_read = byte_time(8 + 6 + read_bytes, baud) + (firmware_latency_us + return_delay_us) * 1e-6
    sync = byte_time(8 + n_servos * (1 + goal_bytes), baud) if n_servos else 0.0
    return n_servos * per_read + sync
